"""foda_jax.runner.driver: the one driver of a run, over a source without jax programs.

* a resumed run's chunks end on multiples of the source's chunk, evaluations come at multiples
  of eval_every and at the end, the evaluation's extra columns are logged, printed and written;
* the source is closed once, also when a chunk raises.
"""
from __future__ import annotations

import json
import types

import numpy as np
import pandas as pd
import pytest

from foda_jax.config import Config
from foda_jax.runner import driver
from foda_jax.runner.options import RunOptions
from foda_jax.runner.spec import RunSpec

LABELS = [{"method": "sac", "seed": 0}, {"method": "sac", "seed": 1}]


def _state(it: int):
    """The few fields of a run-stacked TrainState the driver reads, at iteration ``it``."""
    return types.SimpleNamespace(step=np.full(2, it), diverged_at=np.full(2, -1), nonfinite=np.zeros(2, int),
                                 actor=types.SimpleNamespace(params={}))


class FakeSource:
    """Chunks that only count; an evaluation whose returns are the iteration times the run."""

    chunk_iters = 3

    def __init__(self, fail_at=None):
        self.calls, self.closed, self.fail_at = [], 0, fail_at

    def init(self, state):
        return state if state is not None else _state(0)

    def prepare(self, state, it, total, log):
        self.calls.append(("prepare", it, total))

    def chunk(self, state, it, n):
        if it == self.fail_at:
            raise RuntimeError("the source failed")
        self.calls.append(("chunk", it, n))
        return _state(it + n), {"reward": np.full(2, float(it))}, None, n

    def evaluate(self, state, it, env_steps):
        self.calls.append(("eval", it))
        return np.array([1.0, 2.0]) * it, {"eval_success": np.array([0.0, 1.0])}

    def close(self):
        self.closed += 1


def _spec() -> RunSpec:
    return RunSpec(Config(total_steps=10), LABELS, None, None)


def test_a_resumed_run_cuts_chunks_and_evaluates_on_schedule(tmp_path):
    source, lines = FakeSource(), []
    out = driver.run(_spec(), str(tmp_path), source, RunOptions(eval_every=6, keep_policies=0, progress=False),
                     state=_state(4), log=lines.append)
    assert source.calls == [("prepare", 4, 10), ("chunk", 4, 2), ("eval", 6), ("chunk", 6, 3), ("chunk", 9, 1),
                            ("eval", 10)]
    assert source.closed == 1
    df = pd.read_csv(tmp_path / "metrics.csv")
    assert list(df.env_steps) == [6, 6, 9, 9, 10, 10]
    assert list(df.eval_return.fillna(-1)) == [6, 12, -1, -1, 10, 20]
    assert list(df.eval_success.fillna(-1)) == [0, 1, -1, -1, 0, 1]
    assert sum("eval_success" in line for line in lines) == 2
    with open(tmp_path / "summary.json") as f:
        assert json.load(f)["final_eval"] == [10.0, 20.0]
    assert out["final_eval"] == [10.0, 20.0] and list(out["state"].step) == [10, 10]


def test_the_source_is_closed_when_a_chunk_fails(tmp_path):
    source = FakeSource(fail_at=3)
    with pytest.raises(RuntimeError, match="the source failed"):
        driver.run(_spec(), str(tmp_path), source, RunOptions(eval_every=100, keep_policies=0, progress=False),
                   log=lambda *_: None)
    assert source.closed == 1 and source.calls[-1] == ("chunk", 0, 3)
