"""The one exception type that the CLI turns into a one-line message."""


class UserError(Exception):
    """Bad input from the user: a file, key or value that is not what was expected.

    The message must name the thing (file, key, value) and what was expected. The CLI prints
    ``mcep: error: <message>`` on one line and exits with status 2, with no traceback.
    """


class McepWarning(UserWarning):
    """A setting that is allowed but probably not meant; the CLI prints ``mcep: warning: ...``."""
