"""experiments.diagnostics.determinism: the bitwise state comparison by hand, and the check end to end on the CPU."""
import json
import os

import numpy as np

from experiments.diagnostics import determinism


def test_compare_states_by_hand():
    a = {"x": np.array([1.0, 2.0, np.nan], np.float32), "n": np.array(3, np.int32), "s": np.float32(0.5)}
    same = {"x": np.array([1.0, 2.0, np.nan], np.float32), "n": np.array(3, np.int32), "s": np.float32(0.5)}
    assert determinism.compare_states(a, same) == dict(identical=True, max_abs_diff=0.0, leaves_differing=0)
    off = {"x": np.array([1.0, 2.25, np.nan], np.float32), "n": np.array(4, np.int32), "s": np.float32(0.5)}
    r = determinism.compare_states(a, off)
    assert r == dict(identical=False, max_abs_diff=0.25, leaves_differing=2), r
    zero = {"x": np.zeros(3, np.float32), "n": np.array(3, np.int32), "s": np.float32(-0.0)}
    pos = {"x": np.zeros(3, np.float32), "n": np.array(3, np.int32), "s": np.float32(0.0)}
    assert determinism.compare_states(zero, pos)["identical"]  # -0.0 == 0.0: the same value


def test_pendulum_repeats_bit_for_bit_on_the_cpu(tmp_path, capsys):
    out = str(tmp_path / "d")
    assert determinism.main(["--env", "pendulum", "--num-envs", "4", "--steps", "8", "--repeats", "3",
                             "--out", out]) == 0
    with open(os.path.join(out, "determinism.json")) as f:
        report = json.load(f)
    assert report["all_identical"] and len(report["calls"]) == 2 and report["platform"] == "cpu"
    assert (report["env"], report["num_envs"], report["steps"]) == ("pendulum", 4, 8)
    assert np.isfinite(report["reward_total"]) and report["reward_total"] != 0.0
    assert "identical to the first" in capsys.readouterr().out
    assert determinism.main(["--env", "nope", "--steps", "2"]) == 2
    assert determinism.main(["--env", "pendulum", "--repeats", "1"]) == 2
