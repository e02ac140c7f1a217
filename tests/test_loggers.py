"""--logger tensorboard|wandb: the rows of metrics.jsonl, read back from TensorBoard's event files
(with TensorBoard's own reader) and from W&B's offline run file; metrics.jsonl unchanged."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from mcep.cli import main
from mcep.loggers import scalars

ARGS = [
    "--steps", "60", "--seeds", "0", "1", "--alpha-eval", "5", "10", "--hidden", "16", "16",
    "--batch-size", "32", "--eval-every", "30", "--log-every", "20", "--eval-episodes", "1",
    "--no-progress",
]  # fmt: skip


def rows_of(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


def test_scalars_by_hand():
    train = {"step": 20, "seed": 1, "critic_loss": 2.5, "q_mean": None, "eval_actor_loss": [1, 2]}
    assert scalars(train, ["alpha_5", "alpha_10"]) == {
        "train/critic_loss": 2.5,
        "train/eval_actor_loss/alpha_5": 1.0,
        "train/eval_actor_loss/alpha_10": 2.0,
    }
    ev = {"step": 30, "seed": 0, "policy": "evaluation", "strength": 10.0, "strength_name": "alpha",
          "return_mean": 12.0, "return_std": 1.5, "normalized_score": None, "q_policy": 3.0,
          "q_gap": -1.0, "episodes": 2, "env_id": "Hopper-v5"}  # fmt: skip
    assert scalars(ev, []) == {
        "return/evaluation_alpha_10": 12.0,
        "return_std/evaluation_alpha_10": 1.5,
        "q_policy/evaluation_alpha_10": 3.0,
        "q_gap/evaluation_alpha_10": -1.0,
    }
    assert scalars({"step": 5, "seed": 0, "event": "diverged", "reason": "x"}, []) == {}


@pytest.fixture(scope="module")
def plain_run(hopper_random, tmp_path_factory):
    out = tmp_path_factory.mktemp("plain") / "run"
    assert (
        main(["train", "td3bc-mcep", "--dataset", str(hopper_random), *ARGS, "--out", str(out)])
        == 0
    )
    return out


@pytest.mark.slow
def test_tensorboard_holds_the_rows(plain_run, hopper_random, tmp_path):
    pytest.importorskip("tensorboardX")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "tb"
    argv = ["train", "td3bc-mcep", "--dataset", str(hopper_random), *ARGS, "--out", str(out)]
    assert main([*argv, "--logger", "tensorboard"]) == 0
    # the record: byte for byte that of the same run without a logger
    assert (out / "metrics.jsonl").read_bytes() == (plain_run / "metrics.jsonl").read_bytes()
    assert json.loads((out / "config.json").read_text())["logger"] == ["tensorboard"]

    rows = rows_of(out)
    for seed in (0, 1):
        acc = EventAccumulator(str(out / "tensorboard" / f"seed_{seed}"))
        acc.Reload()
        tags = set(acc.Tags()["scalars"])
        expected: dict[str, dict[int, float]] = {}
        for r in rows:
            if r["seed"] == seed:
                for tag, v in scalars(r, ["alpha_5", "alpha_10"]).items():
                    expected.setdefault(tag, {})[r["step"]] = v
        assert {"train/critic_loss", "train/actor_loss", "train/q_mean"} <= tags
        assert {"train/eval_actor_loss/alpha_5", "normalized_score/evaluation_alpha_10"} <= tags
        assert {"return/target_alpha_2.5", "q_gap/evaluation_alpha_5"} <= tags
        assert tags == set(expected) | {"train/updates_per_s"}
        for tag, by_step in expected.items():
            got = {e.step: e.value for e in acc.Scalars(tag)}
            assert got == pytest.approx(by_step, rel=1e-6, abs=1e-6), tag  # float32 in TB
        rate = acc.Scalars("train/updates_per_s")
        assert [e.step for e in rate] == [20, 40, 60] and all(e.value > 0 for e in rate)
        score = {e.step: e.value for e in acc.Scalars("normalized_score/target_alpha_2.5")}
        assert sorted(score) == [30, 60]


def wandb_records(path: Path):
    """The protobuf records of a W&B run file (its LevelDB-style log: 32 KiB blocks, 7-byte
    record headers, records split FIRST/MIDDLE/LAST across blocks)."""
    from wandb.proto import wandb_internal_pb2 as pb

    data = path.read_bytes()
    ident, magic, _version = struct.unpack("<4sHB", data[:7])
    assert (ident, magic) == (b":W&B", 0xBEE1)
    pos, parts = 7, b""
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:
            pos += left
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        parts += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind == 0 and length == 0:
            break
        if kind in (1, 4):  # FULL or LAST
            record = pb.Record()
            record.ParseFromString(parts)
            parts = b""
            yield record


@pytest.mark.slow
def test_wandb_offline(plain_run, hopper_random, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "cfg"))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "wb"
    argv = ["train", "td3bc-mcep", "--dataset", str(hopper_random), *ARGS, "--out", str(out)]
    extra = ["--logger", "wandb", "--wandb-project", "proj", "--wandb-name", "n1"]
    assert main([*argv, *extra, "--wandb-group", "g1"]) == 0
    assert (out / "metrics.jsonl").read_bytes() == (plain_run / "metrics.jsonl").read_bytes()

    (run_file,) = (out / "wandb").glob("offline-run-*/run-*.wandb")
    history: dict[int, dict] = {}
    meta = None
    for record in wandb_records(run_file):
        kind = record.WhichOneof("record_type")
        if kind == "run":
            meta = (record.run.project, record.run.display_name, record.run.run_group)
            config = {i.key: json.loads(i.value_json) for i in record.run.config.update}
        if kind == "history":
            # a key with "/" is stored as its parts (nested_key)
            items = {
                i.key or "/".join(i.nested_key): json.loads(i.value_json)
                for i in record.history.item
            }
            history.setdefault(items["_step"], {}).update(items)
    assert meta == ("proj", "n1", "g1")
    assert config["algo"] == "td3bc-mcep" and config["logger"] == ["wandb"]
    assert sorted(history) == [20, 30, 40, 60]
    for r in rows_of(out):
        for tag, v in scalars(r, ["alpha_5", "alpha_10"]).items():
            assert history[r["step"]][f"seed_{r['seed']}/{tag}"] == pytest.approx(v, rel=1e-12)
    assert history[60]["seed_1/train/updates_per_s"] > 0


def test_logger_settings(tmp_path):
    import dataclasses

    from mcep.config import RunOptions, TrainConfig, flags_of, from_json, parse_train, to_json
    from mcep.errors import UserError
    from mcep.registry import default_config

    cfg = parse_train(
        "td3bc", ["--dataset", "d.hdf5", "--logger", "tensorboard", "--logger", "wandb"]
    )
    assert cfg.run.logger == ("tensorboard", "wandb")
    record = json.loads(json.dumps(to_json(cfg)))
    assert from_json(record).run.logger == ("tensorboard", "wandb")
    args = flags_of(cfg)
    assert args[args.index("--logger") :][:4] == ["--logger", "tensorboard", "--logger", "wandb"]
    assert parse_train("td3bc", args[1:]).run == cfg.run
    with pytest.raises(UserError, match="logger = \\['csv'\\]: expected a list of one of 'tensorb"):
        from_json({**record, "logger": ["csv"]})
    with pytest.raises(UserError, match="each logger once"):
        from_json({**record, "logger": ["wandb", "wandb"]})
    # a record without loggers (older runs) reads as none
    old = {k: v for k, v in record.items() if not k.startswith(("logger", "wandb"))}
    assert from_json(old).run.logger == ()
    plain = TrainConfig("td3bc", RunOptions(dataset="d.hdf5"), default_config("td3bc"))
    assert "--logger" not in flags_of(dataclasses.replace(plain))
