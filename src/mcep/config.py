"""What a training run is: the shared run options plus one algorithm's own config.

``mcep train ALGO [OPTIONS]`` builds a :class:`TrainConfig` from the run options
(:class:`RunOptions`) and the config class of ALGO (``mcep.registry``), and nothing else: a
flag of another algorithm is an error. A run directory's ``config.json`` is the flat record
``{"algo", "mcep_version", <run options>, <algorithm fields>}`` with every value resolved
(none left for the code to pick), the same fields a sweep file's ``[train]`` table takes.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, Union, get_args, get_origin, get_type_hints

import tyro

from mcep.errors import UserError

Q_BOUND_FACTOR = 10.0
"""The default divergence guard (``q_bound``) trips at this many times the largest |Q| the data
allows, max|r| / (1 - discount) (mcep.train.default_q_bound)."""


@dataclass
class RunOptions:
    """Run options (every algorithm): data, length, seeds, evaluation, output."""

    dataset: str
    """D4RL HDF5 file, Minari directory or id."""
    env: str | None = None
    """Gymnasium environment to evaluate in (default: the dataset's own env id; recorded)."""
    max_action: float | None = None
    """Policies act in [-it, it] (default: the env's bound; recorded)."""
    steps: int = 1_000_000
    """Total number of gradient updates."""
    seeds: tuple[int, ...] = (0,)
    """Seeds, trained vectorised in one process."""
    eval_every: int = 5000
    """Evaluate every policy (and checkpoint) every this many updates, and at the end."""
    eval_episodes: int = 10
    """Episodes per policy per evaluation."""
    out: str = "runs/train"
    """Run directory: config.json, run.json, metrics.jsonl, checkpoints/."""
    batch_size: int = 256
    """Transitions per update."""
    log_every: int = 1000
    """Write a training row (means over the last updates) every this many updates."""
    keep_checkpoints: int = 2
    """Latest checkpoints kept (one per eval)."""
    q_bound: float | None = None
    """Divergence guard: bound on |mean Q| (default 10 max|r| / (1 - discount); 0: none)."""
    progress: bool = True
    """Show a progress bar."""
    logger: Annotated[tuple[Literal["tensorboard", "wandb"], ...], tyro.conf.UseAppendAction] = ()
    """Also log to TensorBoard or W&B."""
    wandb_project: str = "mcep"
    """W&B project."""
    wandb_name: str = ""
    """W&B run name ("": --out's name)."""
    wandb_group: str = ""
    """W&B group ("": none)."""


# Where a run's rows are also sent: they change no number, so a resumed run or a sweep job
# may differ from its record in them.
LOGGER_FIELDS = ("logger", "wandb_project", "wandb_name", "wandb_group")


@dataclass
class TrainConfig:
    """One training run: which algorithm, its config, and the run options."""

    algo: str
    run: RunOptions
    params: Any  # the config dataclass of ``algo`` (mcep.registry)


RUN_FIELDS = tuple(f.name for f in dataclasses.fields(RunOptions))
NOT_RECORDED_DIFFERENCES = ("steps", "progress", "out", "mcep_version", *LOGGER_FIELDS)


def _command_type(config_cls: type) -> type:
    """The dataclass tyro parses for one algorithm: run options and its config, flat flags."""
    import tyro

    omit = tyro.conf.OmitArgPrefixes
    # Built with real types: this module's annotations are strings (PEP 563).
    command = dataclasses.make_dataclass(
        "Command",
        [
            ("run", Annotated[RunOptions, omit]),
            ("algorithm", Annotated[config_cls, omit], field(default_factory=config_cls)),
        ],
    )
    command.__doc__ = config_cls.__doc__
    return command


# ----------------------------------------------------------------------------------------------
# flags


def flag_names(config_cls: type) -> set[str]:
    """Every flag `mcep train` accepts for an algorithm with config ``config_cls``."""
    hints = {**get_type_hints(RunOptions), **get_type_hints(config_cls)}
    names = {"-h", "--help"}
    for name, hint in hints.items():
        flag = "--" + name.replace("_", "-")
        names.add(flag)
        if hint is bool:
            names.add("--no-" + name.replace("_", "-"))
    return names


def check_flags(algo: str, argv: list[str]) -> None:
    """A flag that ``algo`` does not take: one error naming it (and whose flag it is)."""
    from mcep.registry import entries, entry

    own = flag_names(entry(algo).config)
    for arg in argv:
        if not arg.startswith("--"):
            continue
        flag = arg.split("=", 1)[0]
        if flag in own:
            continue
        others = [n for n, e in entries().items() if flag in flag_names(e.config)]
        if others:
            raise UserError(
                f"{flag} does not apply to {algo} (it is a flag of {', '.join(others)}); "
                f"see mcep train {algo} --help"
            )
        close = difflib.get_close_matches(flag, sorted(own), n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise UserError(f"{flag}: not a flag of mcep train {algo}{hint}")


def parse_train(algo: str, argv: list[str]) -> TrainConfig:
    """``mcep train ALGO ARGS...`` -> its config (flags of other algorithms refused)."""
    import tyro

    from mcep.registry import entry

    e = entry(algo)
    check_flags(algo, argv)
    cmd = tyro.cli(
        _command_type(e.config),
        args=argv,
        prog=f"mcep train {algo}",
        description=f"Train {algo}. {e.config.__doc__}",
    )
    cfg = TrainConfig(algo, cmd.run, cmd.algorithm)
    validate(cfg)
    return cfg


# ----------------------------------------------------------------------------------------------
# checks and resolution


def strength_fields(algo: str) -> list[str]:
    """The config fields of ``algo``'s constraint strengths (target, then evaluation)."""
    from mcep.registry import entry

    e = entry(algo)
    return [f for f in (e.target_field, e.eval_field) if f is not None]


def validate(cfg: TrainConfig) -> None:
    """Values no run can use: a one-line error naming the flag (an unknown algorithm too, by
    way of strength_fields)."""
    run = cfg.run
    if not run.dataset:
        raise UserError("--dataset is required (a D4RL .hdf5 file, Minari directory or id)")
    for name in ("steps", "eval_every", "eval_episodes", "batch_size", "log_every"):
        if getattr(run, name) <= 0:
            raise UserError(
                f"--{name.replace('_', '-')} must be positive, got {getattr(run, name)}"
            )
    if run.max_action is not None and not run.max_action > 0:
        raise UserError(f"--max-action must be positive, got {run.max_action}")
    if run.q_bound is not None and not run.q_bound >= 0:
        raise UserError(f"--q-bound must be >= 0 (0: no bound), got {run.q_bound}")
    if run.keep_checkpoints < 1:
        raise UserError(f"--keep-checkpoints must be at least 1, got {run.keep_checkpoints}")
    if not run.seeds:
        raise UserError("--seeds: give at least one seed")
    if len(set(run.seeds)) != len(run.seeds):
        raise UserError(f"--seeds {' '.join(map(str, run.seeds))}: seeds must differ")
    for name in strength_fields(cfg.algo):
        value = getattr(cfg.params, name)
        values = value if isinstance(value, tuple) else (value,)
        flag = "--" + name.replace("_", "-")
        if not values:
            raise UserError(f"{flag}: give at least one evaluation strength")
        bad = [v for v in values if not v > 0]
        if bad:
            raise UserError(f"{flag} {bad[0]:g}: constraint strengths must be positive")
    for name in run.logger:
        if name not in ("tensorboard", "wandb"):
            raise UserError(f"--logger {name}: expected tensorboard or wandb")
    if len(set(run.logger)) != len(run.logger):
        raise UserError(f"--logger {' '.join(run.logger)}: each logger once")
    top = getattr(cfg.params, "top_fraction", None)
    if top is not None and not 0.0 < top <= 1.0:
        raise UserError(f"--top-fraction must be in (0, 1], got {top}")


def resolve(cfg: TrainConfig, env_id: str, act_dim: int) -> TrainConfig:
    """Every value the code would pick, filled in: the env, and the algorithm's own
    (``resolved(facts)`` of its config class, then an unset evaluation lr = the actor lr)."""
    from mcep.algos.base import RunFacts

    params = cfg.params
    if hasattr(params, "resolved"):
        params = params.resolved(RunFacts(cfg.run.dataset, cfg.run.steps, act_dim))
    if getattr(params, "eval_actor_lr", 0.0) is None:
        params = dataclasses.replace(params, eval_actor_lr=params.actor_lr)
    run = dataclasses.replace(cfg.run, env=cfg.run.env or env_id)
    return TrainConfig(cfg.algo, run, params)


# ----------------------------------------------------------------------------------------------
# the record: config.json and sweep files


def to_json(cfg: TrainConfig) -> dict:
    from mcep import __version__

    return {
        "algo": cfg.algo,
        "mcep_version": __version__,
        **dataclasses.asdict(cfg.run),
        **dataclasses.asdict(cfg.params),
    }


def expected_kind(hint: Any, value: Any) -> str | None:
    """None when ``value`` (from JSON or TOML) fits the field type ``hint``; else what the
    field takes, for the error message. Integers pass as floats; bools only as bools."""
    origin, args = get_origin(hint), get_args(hint)
    if origin is Annotated:
        return expected_kind(args[0], value)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        wants = [expected_kind(a, value) for a in args if a is not type(None)]
        return None if None in wants else " or ".join(w for w in wants if w)
    if origin is Literal:
        return None if value in args else "one of " + ", ".join(map(repr, args))
    if origin is tuple:
        if not isinstance(value, list | tuple):
            return "a list"
        bad = [w for w in (expected_kind(args[0], v) for v in value) if w]
        return f"a list of {bad[0]}" if bad else None
    if hint is bool:
        return None if isinstance(value, bool) else "true or false"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    if hint is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return None if ok else "a number"
    if hint is str:
        return None if isinstance(value, str) else "a string"
    return None  # a type this check does not know: the config class's own checks apply


def check_kinds(cls: type, d: dict, where: str) -> None:
    """A one-line error for the first value of ``d`` that ``cls``'s field cannot take (a sweep
    file's or a record's values skip the CLI parser, which checks the same on the command line)."""
    hints = get_type_hints(cls, include_extras=True)
    for key, value in d.items():
        want = expected_kind(hints[key], value) if key in hints else None
        if want:
            raise UserError(f"{where}: {key} = {value!r}: expected {want}")


def _typed(cls: type, d: dict) -> dict:
    """JSON values as ``cls``'s fields want them: lists back to tuples."""
    hints = get_type_hints(cls)
    out = {}
    for k, v in d.items():
        if isinstance(v, list) and "tuple" in str(hints.get(k, "")):
            v = tuple(v)
        out[k] = v
    return out


# Settings added after runs were recorded without them, with the value those runs ran with
# (a new default applies to new runs only): CRR's policy head became Acme's in mcep 0.2.
RECORD_DEFAULTS = {"policy_head": "clipped"}


def with_record_defaults(record: dict) -> dict:
    """A run's config.json with :data:`RECORD_DEFAULTS` filled in where its algorithm has the
    setting and the record lacks it (records before 0.2: :func:`from_legacy_json`)."""
    from mcep.registry import entries

    if not isinstance(record, dict) or is_legacy(record):
        return record
    found = entries().get(record.get("algo"))
    if found is None:  # no or an unknown algorithm: from_json says so
        return record
    own = {f.name for f in dataclasses.fields(found.config)}
    return {**{k: v for k, v in RECORD_DEFAULTS.items() if k in own}, **record}


def from_json(d: dict, where: str = "config") -> TrainConfig:
    """A :class:`TrainConfig` from its flat record (or a sweep job's settings). Records of
    mcep before 0.2 (nested per-family tables, nulls) are converted (``from_legacy_json``)."""
    from mcep.registry import entry

    if is_legacy(d):
        return from_legacy_json(d)
    d = dict(d)
    d.pop("mcep_version", None)
    algo = d.pop("algo", None)
    if not isinstance(algo, str):
        raise UserError(f"{where}: 'algo' (the algorithm's name) is required")
    config_cls = entry(algo).config
    own = [f.name for f in dataclasses.fields(config_cls)]
    for key in d:
        if key not in RUN_FIELDS and key not in own:
            close = difflib.get_close_matches(key, [*RUN_FIELDS, *own], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise UserError(f"{where}: {key!r} is not a setting of {algo}{hint}")
    run = {k: v for k, v in d.items() if k in RUN_FIELDS}
    if "dataset" not in run:
        raise UserError(f"{where}: no dataset")
    check_kinds(RunOptions, run, where)
    check_kinds(config_cls, {k: v for k, v in d.items() if k in own}, where)
    try:
        cfg = TrainConfig(
            algo,
            RunOptions(**_typed(RunOptions, run)),
            config_cls(**_typed(config_cls, {k: v for k, v in d.items() if k in own})),
        )
    except TypeError as err:
        raise UserError(f"{where}: {err}") from None
    validate(cfg)
    return cfg


def differing_settings(old: dict, new: dict) -> list[str]:
    """Keys whose values differ between two records, except those that may change between
    segments of one run (steps, progress, out, version, loggers) and values ``new`` leaves to
    the code (None: resolved when the run starts, e.g. env)."""
    keys = sorted(set(old) | set(new))
    return [
        k
        for k in keys
        if k not in NOT_RECORDED_DIFFERENCES and new.get(k) is not None and old.get(k) != new.get(k)
    ]


# ----------------------------------------------------------------------------------------------
# run directories written before mcep 0.2

# Their config.json held one flat strength field per family (null = the registry's default)
# and every family's hyper-parameters as a nested table.
_LEGACY_FAMILY = {"td3bc": "td3bc", "awac": "awac", "dql": "dql", "iql": "iql", "eql": "eql",
                  "crr": "crr", "cql": "cql", "bc": "bc", "bc-10": "bc"}  # fmt: skip
_LEGACY_STRENGTHS = {  # family -> ((old field, new field, the registry's old default), ...)
    "td3bc": (("alpha_target", "alpha_target", 2.5), ("alpha_eval", "alpha_eval", (10.0,))),
    "awac": (("lambda_target", "lambda_target", 1.0), ("lambda_eval", "lambda_eval", (0.6,))),
    "dql": (("eta_target", "eta_target", 1.0), ("eta_eval", "eta_eval", (2.5,))),
    "iql": (("beta_target", "beta_target", 3.0), ("beta_eval", "beta_eval", (10.0,))),
    "eql": (("beta_target", "beta_target", 3.0), ("beta_eval", "beta_eval", (10.0,))),
    "crr": (("crr_beta_target", "beta_target", 1.0), ("crr_beta_eval", "beta_eval", (0.6,))),
    "cql": (("cql_min_q_weight", "min_q_weight", 5.0),),
    "bc": (),
}


def is_legacy(d: dict) -> bool:
    return "mcep_version" not in d and isinstance(d.get("td3bc"), dict)


def from_legacy_json(d: dict) -> TrainConfig:
    """An old record as the run it describes: the values the old registry picked for its
    nulls are filled in (the resolution that needs the dataset waits for :func:`resolve`)."""
    from mcep.registry import entry

    algo = d["algo"]
    config_cls = entry(algo).config
    family = _LEGACY_FAMILY[algo[: -len("-mcep")] if algo.endswith("-mcep") else algo]
    own = {f.name for f in dataclasses.fields(config_cls)}
    values = {k: v for k, v in (d.get(family) or {}).items() if k in own}
    for old, new, default in _LEGACY_STRENGTHS[family]:
        if new in own:
            given = d.get(old)
            values[new] = default if given is None else given
    if "eval_actor_lr" in own:
        values["eval_actor_lr"] = d.get("eval_actor_lr")
    values |= {k: v for k, v in RECORD_DEFAULTS.items() if k in own and k not in values}
    if "reward_scale" in own:
        values["reward_scale"] = d.get("reward_scale", True)
    if "top_fraction" in own:
        values["top_fraction"] = d.get("bc_top_fraction", 0.1)
    if "decay_steps" in own and values.get("decay_steps") is None:
        values["decay_steps"] = d.get("steps")  # the old registry used the run's --steps
    seeds = d.get("seeds") or [d.get("seed", 0)]
    run = {k: d[k] for k in RUN_FIELDS if k in d and k != "seeds"}
    return TrainConfig(
        algo,
        RunOptions(**_typed(RunOptions, {**run, "seeds": seeds})),
        config_cls(**_typed(config_cls, values)),
    )


def flags_of(cfg: TrainConfig) -> list[str]:
    """``mcep train`` arguments that re-create ``cfg`` (values that differ from the defaults,
    and always the dataset and the output)."""
    from mcep.registry import default_config

    args = [cfg.algo]
    ref = {
        **dataclasses.asdict(RunOptions(dataset="")),
        **dataclasses.asdict(default_config(cfg.algo)),
    }
    settings = {**dataclasses.asdict(cfg.run), **dataclasses.asdict(cfg.params)}
    for key, value in settings.items():
        if key == "progress" or (value == ref.get(key) and key not in ("dataset", "out")):
            continue
        name = "--" + key.replace("_", "-")
        if key == "logger":  # one flag per logger (tyro's append action)
            for logger in value:
                args += [name, logger]
        elif isinstance(value, bool):
            args.append(name if value else "--no-" + key.replace("_", "-"))
        elif isinstance(value, (list, tuple)):
            args += [name, *(format(v) for v in value)]
        elif value is None:
            args += [name, "None"]
        else:
            args += [name, str(value)]
    return args
