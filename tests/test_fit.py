"""foda_jax.fit (foda_jax.fitting): one call trains into an ordinary run directory and returns its policies and metrics."""
import os

import numpy as np
import pytest

import foda_jax
from foda_jax.config import ConfigError
from foda_jax.fitting import flag_args

TINY = dict(hidden=[16, 16], batch_size=16, buffer_size=2000, fast_size=100, warmup=200, chunk_steps=200,
            eval_every=400, eval_episodes=2)


def test_flag_args():
    assert flag_args({"num_envs": 16, "eta0": [5, 10], "precompile": True, "flat_adam": False, "seed": None}) == [
        "--num-envs=16", "--eta0=5,10", "--precompile", "--no-flat-adam"]


def test_fit_trains_and_returns_each_run(tmp_path):
    seen = []
    out = foda_jax.fit("pendulum", method=["sac", "foda"], seeds=1, steps=800, run_dir=str(tmp_path / "run"),
                       callback=lambda step, rows: seen.append((step, rows)), **TINY)
    assert sorted(out.policies) == ["foda_seed0", "sac_seed0"]
    pi = out.policies["foda_seed0"]
    assert pi.cfg.method == "foda" and pi.env_step == 800 and np.asarray(pi(np.zeros(3))).shape == (1,)
    assert os.path.exists(os.path.join(out.run_dir, "checkpoints")) and len(out.summary["final_eval"]) == 2
    assert set(out.metrics["run"]) == {0, 1} and out.metrics["env_steps"].max() == 800
    # the callback saw every logged chunk, run by run, with the evaluations where they ran
    assert [s for s, _ in seen] == sorted(set(out.metrics["env_steps"]))
    evals = [rows["foda_seed0"]["eval_return"] for s, rows in seen if "eval_return" in rows["foda_seed0"]]
    assert len(evals) == 2 and evals[-1] == pytest.approx(out.summary["final_eval"][1])


def test_fit_bad_input_raises(tmp_path, capsys):
    with pytest.raises(ConfigError, match="bad input"):
        foda_jax.fit("pendulum", method="nope", steps=100, run_dir=str(tmp_path / "x"))
    assert "unknown method" in capsys.readouterr().err
