"""A checkpoint that is not the run's own is refused, not reported as the run's (``foda_jax.evaluate``,
``--resume``; docs/runs.md, "Faults").

A pointmass checkpoint copied into a pendulum run's ``checkpoints/``, and a
200-step checkpoint put in place of the run's 400, are refused in one line
(exit 2) by ``python -m foda_jax.evaluate`` and by ``python -m foda_jax.train
--resume`` (subprocesses); the run's own checkpoints still evaluate.
"""
from __future__ import annotations

import shutil
import subprocess
import sys

import pytest
from test_faults import ENV, one_line

from foda_jax import cli, evaluate

FLAGS = ["--method", "sac,foda", "--num-seeds", "1", "--hidden", "16,16", "--batch-size", "16",
         "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100", "--chunk-steps", "100",
         "--eval-every", "200", "--checkpoint-every", "200", "--eval-episodes", "2", "--no-progress"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(pendulum run with checkpoints 200 and 400, pointmass run with checkpoint 200)."""
    root = tmp_path_factory.mktemp("foreign")
    pendulum, pointmass = root / "pendulum", root / "pointmass"
    assert cli.main(FLAGS + ["--env", "pendulum", "--steps", "400", "--run-dir", str(pendulum)]) == 0
    assert cli.main(FLAGS + ["--env", "pointmass", "--steps", "200", "--run-dir", str(pointmass)]) == 0
    return pendulum, pointmass


def swapped(src, tmp_path, name, step, replacement):
    """A copy of run ``src`` whose checkpoint ``step`` is replaced by the checkpoint folder ``replacement``."""
    d = shutil.copytree(src, tmp_path / name)
    shutil.rmtree(d / "checkpoints" / str(step))
    shutil.copytree(replacement, d / "checkpoints" / str(step))
    return d


def test_foreign_or_moved_checkpoint_is_refused(runs, tmp_path, capsys):
    pendulum, pointmass = runs
    foreign = swapped(pendulum, tmp_path, "foreign", 200, pointmass / "checkpoints" / "200")
    moved = swapped(pendulum, tmp_path, "moved", 400, pendulum / "checkpoints" / "200")
    todo = [(["foda_jax.evaluate", foreign, "--step", "200", "--episodes", "2"], ["env", "pointmass", "pendulum"]),
            (["foda_jax.evaluate", moved, "--episodes", "2"], ["checkpoint 400", "env step 200"]),
            (["foda_jax.train", "--resume", moved, "--no-progress"], ["checkpoint 400", "env step 200"])]
    procs = [subprocess.Popen([sys.executable, "-m", *map(str, argv)], env=ENV, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for argv, _ in todo]
    for (argv, words), p in zip(todo, procs):
        out, err = p.communicate(timeout=300)
        one_line(err, p.returncode, 2, *words)
        assert "return" not in out, (argv, out)
    assert evaluate.main([str(pendulum), "--episodes", "2"]) == 0  # the run's own checkpoints: accepted
    assert evaluate.main([str(pendulum), "--step", "200", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "env step       400" in out and "env step       200" in out
