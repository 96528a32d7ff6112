"""Labelled logs: TensorBoard events per run, per-group console lines and curves, optional W&B."""
from __future__ import annotations

import glob
import json
import os
import struct
import sys
import types

import numpy as np
import pytest

from foda_jax import cli
from foda_jax.config import ConfigError
from foda_jax.runner.report import logs, records, tensorboard, tracking

LABELS = [{"method": "sac", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0},
          {"method": "sac", "seed": 1, "eta0": 10.0, "lfiw_temp": 5.0},
          {"method": "foda", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0},
          {"method": "foda", "seed": 0, "eta0": 5.0, "lfiw_temp": 5.0}]


def read_events(run_tb_dir):
    """Every tensorboard Event in a run's directory, parsed from its TFRecord files with tensorboardX's proto."""
    from tensorboardX.proto import event_pb2

    events = []
    for path in sorted(glob.glob(os.path.join(run_tb_dir, "events.out.tfevents.*"))):
        with open(path, "rb") as f:
            while True:
                head = f.read(12)  # uint64 length, uint32 its crc
                if len(head) < 12:
                    break
                (n,) = struct.unpack("<Q", head[:8])
                events.append(event_pb2.Event.FromString(f.read(n)))
                f.read(4)  # data crc
    return events


def scalars(run_tb_dir) -> dict:
    """tag -> [(step, value)] of a run's scalar events."""
    out = {}
    for e in read_events(run_tb_dir):
        for v in e.summary.value:
            if v.WhichOneof("value") == "simple_value":
                out.setdefault(v.tag, []).append((e.step, v.simple_value))
    return out


def all_tags(run_tb_dir) -> set:
    """Every summary tag in a run's events (scalars, text, hparams)."""
    return {v.tag for e in read_events(run_tb_dir) for v in e.summary.value}


def test_tags_are_grouped():
    assert tensorboard.tag("critic_loss") == "losses/critic_loss"
    assert tensorboard.tag("eval_return") == "eval/eval_return"
    assert tensorboard.tag("f_t_corr") == "weights/f_t_corr"
    assert tensorboard.tag("eta") == "weights/eta"
    assert tensorboard.tag("env_steps_per_s") == "speed/env_steps_per_s"
    assert tensorboard.tag("train_return") == "train/train_return"
    assert tensorboard.tag("something_new") == "other/something_new"


def test_one_event_directory_per_run(tmp_path):
    pytest.importorskip("tensorboardX")
    w = tensorboard.RunWriters(str(tmp_path), LABELS, {"env": "pendulum", "hidden": [16, 16]})
    w.scalars(100, {"critic_loss": [1.0, 2.0, 3.0, 4.0], "eval_return": [5.0, np.nan, 7.0, 8.0],
                    "f_q10": [np.nan, np.nan, 0.5, 0.6]})
    w.speed(100, {"env_steps_per_s": 1234.0})
    w.close()
    dirs = sorted(os.listdir(tmp_path / "tb"))
    assert dirs == sorted(["sac_seed0", "sac_seed1", "foda_eta0-10_seed0", "foda_eta0-5_seed0"])
    foda = scalars(tmp_path / "tb" / "foda_eta0-5_seed0")
    assert foda["losses/critic_loss"] == [(100, 4.0)] and foda["eval/eval_return"] == [(100, 8.0)]
    assert foda["weights/f_q10"] == [(100, pytest.approx(0.6))]
    assert foda["speed/env_steps_per_s"] == [(100, 1234.0)]
    sac1 = scalars(tmp_path / "tb" / "sac_seed1")
    assert "eval/eval_return" not in sac1 and "weights/f_q10" not in sac1  # NaNs are not written
    tags = all_tags(tmp_path / "tb" / "sac_seed0")
    assert {"_hparams_/experiment", "_hparams_/session_start_info", "config/text_summary"} <= tags


def test_hparams_hold_the_runs_own_record():
    config = {"env": "pendulum", "method": "sac", "hidden": [16, 16], "learners": ["disc", "value"]}
    assert tensorboard.hparams_of(records.run_record(config, LABELS, 2)) == {
        "name": "foda_eta0-10_seed0", "method": "foda", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0,
        "learners": '["disc", "value"]', "env": "pendulum", "hidden": "[16, 16]"}
    assert tensorboard.hparams_of(records.run_record(config, LABELS, 0)) == {
        "name": "sac_seed0", "method": "sac", "seed": 0, "learners": "[]", "env": "pendulum", "hidden": "[16, 16]"}


def test_missing_tensorboardx_is_said_once(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    said = []
    w = tensorboard.RunWriters(str(tmp_path), LABELS, {}, say=said.append)
    w.scalars(1, {"critic_loss": [1.0] * 4})
    w.close()
    assert said == [tensorboard.MISSING_NOTE] and not w.enabled and not (tmp_path / "tb").exists()


def test_console_reports_each_group():
    line = logs.eval_line(200, LABELS, [1.0, 3.0, 10.0, np.nan])
    assert line.startswith("env_steps       200  eval_return  sac ")
    assert "sac 2.00 +- 1.00 (2 runs)" in line
    assert "foda_eta0-10 10.00 +- 0.00 (1 run)" in line and "foda_eta0-5 nan +- nan (0 runs)" in line
    assert logs.group_means(LABELS, [1.0, 3.0, 10.0, 4.0]) == {"sac": 2.0, "foda_eta0-10": 10.0,
                                                                 "foda_eta0-5": 4.0}
    # one eta0: the console's groups are the tables' variants
    one = [lab for lab in LABELS if lab["eta0"] == 10.0]
    assert list(logs.group_means(one, [1.0, 3.0, 10.0])) == ["sac", "foda"]


def test_curve_draws_one_series_per_group():
    text = logs.ascii_curves([100, 200, 300], {"sac": [0.0, 1.0, 2.0], "foda_eta0-10": [2.0, 1.0, 0.0]},
                               height=3)
    rows = text.splitlines()
    assert rows[0].endswith("|o *") and rows[2].endswith("|* o")  # top row: the highest values
    assert rows[1].endswith("| o ")  # where both cross, the later group's marker is drawn
    assert rows[-1].strip() == "* sac  o foda_eta0-10"
    assert logs.ascii_curves([1], {"sac": [np.nan]}) == "(no evaluations)"


def test_track_without_wandb_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)
    assert tracking.open_tracker(False, "run", LABELS, {}) is None  # off: wandb never imported
    with pytest.raises(ConfigError, match=r"--track needs the wandb package.*pip install wandb") as e:
        tracking.open_tracker(True, "run", LABELS, {})
    assert "\n" not in str(e.value)


GRID = ["--env", "pendulum", "--method", "sac,foda", "--eta0", "5,10", "--num-seeds", "1", "--hidden", "16,16",
        "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
        "--chunk-steps", "100", "--eval-every", "100", "--eval-episodes", "2", "--steps", "200", "--no-progress"]


def test_a_grid_logs_each_run_and_group(tmp_path, capsys):
    """SAC and FoDA at two eta0 in one program: TensorBoard directories and tags per run, one
    console mean per group (never one over the whole program), one curve series per group."""
    pytest.importorskip("tensorboardX")
    d = tmp_path / "run"
    assert cli.main(GRID + ["--run-dir", str(d)]) == 0
    out = capsys.readouterr().out
    lines = [line for line in out.splitlines() if line.startswith("env_steps")]
    assert len(lines) == 2 and all("eval_return  sac " in line for line in lines)
    for line in lines:
        assert "| foda_eta0-5 " in line and "| foda_eta0-10 " in line and line.count("(1 run)") == 3
    assert "* sac  o foda_eta0-5  + foda_eta0-10" in out  # the curve's legend
    runs = ["sac_seed0", "foda_eta0-5_seed0", "foda_eta0-10_seed0"]
    assert sorted(os.listdir(d / "tb")) == sorted(runs)
    for name in runs:
        tags = scalars(d / "tb" / name)
        assert [s for s, _ in tags["eval/eval_return"]] == [100, 200]
        assert [s for s, _ in tags["losses/critic_loss"]] == [200]  # NaN during warm-up: not written
        for t in ("losses/actor_loss", "weights/w_mean", "weights/ess",
                  "train/reward", "speed/env_steps_per_s", "speed/chunk_s"):
            assert t in tags, (name, t)
        foda_only = ("losses/disc_loss", "losses/v_loss", "weights/f_q10", "weights/f_median",
                     "weights/delta_neg", "weights/f_t_corr")
        for t in foda_only:  # sac's run trains no discriminator nor value net (run groups, on on the CPU)
            assert (t in tags) == name.startswith("foda"), (name, t)
        assert {"_hparams_/experiment", "config/text_summary"} <= all_tags(d / "tb" / name)
    # each run's events hold its own numbers (metrics.csv's)
    import pandas as pd

    df = pd.read_csv(d / "metrics.csv")
    for r, name in enumerate(runs):
        want = df[(df["run"] == r) & (df["env_steps"] == 200)]["eval_return"].item()
        assert scalars(d / "tb" / name)["eval/eval_return"][-1][1] == pytest.approx(want)


def test_track_flag_parses_and_needs_wandb(tmp_path, monkeypatch, capsys):
    args = cli.parser().parse_args(["--track", "--wandb-project", "p", "--wandb-entity", "me"])
    assert (args.track, args.wandb_project, args.wandb_entity) == (True, "p", "me")
    assert cli.parser().parse_args([]).track is False
    monkeypatch.setitem(sys.modules, "wandb", None)
    d = tmp_path / "run"
    assert cli.main(GRID + ["--run-dir", str(d), "--track"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--track needs the wandb package" in err[0]
    assert not d.exists()  # refused before anything ran


class FakeRun:
    """One stand-in W&B run: its init arguments, its log calls, whether it finished."""

    def __init__(self, kwargs):
        self.kwargs, self.logs, self.finished = kwargs, [], False

    def log(self, row, step):
        self.logs.append((step, dict(row)))

    def finish(self):
        self.finished = True


class FakeWandb:
    """Stands in for the wandb module: one FakeRun per init, ids from a counter."""

    def __init__(self):
        self.runs, self.count = [], 0
        self.util = types.SimpleNamespace(generate_id=self._id)

    def _id(self):
        self.count += 1
        return f"id{self.count}"

    def init(self, **kwargs):
        self.runs.append(FakeRun(kwargs))
        return self.runs[-1]


def test_track_logs_each_run_to_its_own_wandb_run(tmp_path, monkeypatch):
    """--track with a stand-in wandb, the CleanRL way: one W&B run per training run, named like it, grouped
    by task and variant, its own record as config, its metrics at their env steps with metrics.csv's values,
    all finished; a resume continues the same W&B runs (their ids kept in the run directory)."""
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    d = tmp_path / "run"
    assert cli.main(GRID + ["--run-dir", str(d), "--track", "--wandb-project", "p", "--wandb-entity", "me"]) == 0
    runs = ["sac_seed0", "foda_eta0-5_seed0", "foda_eta0-10_seed0"]
    assert [r.kwargs["name"] for r in fake.runs] == [f"run/{n}" for n in runs] and all(r.finished for r in fake.runs)
    sac, foda5, _ = (r.kwargs for r in fake.runs)
    assert (sac["project"], sac["entity"], sac["dir"], sac["resume"]) == ("p", "me", str(d), "allow")
    assert [r.kwargs["group"] for r in fake.runs] == ["pendulum/sac", "pendulum/foda_eta0-5", "pendulum/foda_eta0-10"]
    assert (sac["config"]["method"], sac["config"]["learners"], "eta0" in sac["config"]) == ("sac", [], False)
    assert (foda5["config"]["method"], foda5["config"]["eta0"], foda5["config"]["hidden"]) == ("foda", 5.0, [16, 16])
    assert json.loads((d / "wandb_runs.json").read_text()) == {n: f"id{i + 1}" for i, n in enumerate(runs)}
    import pandas as pd

    df = pd.read_csv(d / "metrics.csv")
    for r, run in enumerate(fake.runs):
        evals = {step: row["eval/eval_return"] for step, row in run.logs if "eval/eval_return" in row}
        for step in (100, 200):
            want = df[(df["run"] == r) & (df["env_steps"] == step)]["eval_return"].item()
            assert evals[step] == pytest.approx(want)
        assert all(row["env_steps"] == step for step, row in run.logs)
    keys = {k for _, row in fake.runs[1].logs for k in row}
    assert "weights/f_median" in keys and "speed/env_steps_per_s" in keys
    assert not any(k.endswith("critic_loss") for s, row in fake.runs[0].logs if s == 100 for k in row)  # NaN: not logged
    # a resume continues the same three W&B runs
    again = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", again)
    assert cli.main(["--resume", str(d), "--steps", "300", "--track", "--wandb-project", "p"]) == 0
    assert [r.kwargs["id"] for r in again.runs] == ["id1", "id2", "id3"] and again.count == 0
