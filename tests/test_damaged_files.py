"""A damaged small state file (truncated JSON) is refused in one line that names it, not a bare
JSON error: the reader of atomic files and a policy's best.json; a comparison task's task.json,
only a record, is written again."""
import pytest

from foda_jax import cli, compare, load_policy
from foda_jax.config import ConfigError
from foda_jax.runner.rundir import atomic

TINY = ["--hidden=8,8", "--batch-size=8", "--buffer-size=1000", "--fast-size=10", "--warmup=100",
        "--chunk-steps=100", "--eval-every=200", "--eval-episodes=1", "--no-progress"]


def test_read_json_names_the_damaged_file(tmp_path):
    good, bad = tmp_path / "good.json", tmp_path / "bad.json"
    atomic.write_json(str(good), {"a": 1})
    assert atomic.read_json(str(good)) == {"a": 1}
    bad.write_text('{"env_step": 4')
    with pytest.raises(ConfigError, match=r"bad\.json is damaged \(not JSON: .*\); restore it or remove it"):
        atomic.read_json(str(bad))

    class Mine(ConfigError):
        pass
    with pytest.raises(Mine):
        atomic.read_json(str(bad), Mine)


def test_a_truncated_best_json_is_named(tmp_path):
    d = tmp_path / "run"
    assert cli.main(["--env=pendulum", "--steps=400", f"--run-dir={d}", *TINY]) == 0
    best = d / "policies" / "foda_seed0" / "best.json"
    best.write_text(best.read_text()[:7])
    with pytest.raises(ConfigError, match="best.json is damaged"):
        load_policy(str(d), step="best")


def test_a_truncated_task_json_is_written_again_on_resume(tmp_path, capsys):
    """task.json only records a task (its checkpoint is its identity): a truncated one loses
    nothing and a --resume writes it again."""
    d = tmp_path / "cmp"
    argv = ["--suite=builtin", "--tasks=pendulum", "--method=sac", "--num-seeds=1", "--steps=200",
            f"--run-dir={d}", "--no-plots", *TINY]
    assert compare.main(argv) == 0
    task = d / "pendulum" / "task.json"
    whole = atomic.read_json(str(task))
    task.write_text(task.read_text()[:20])
    capsys.readouterr()
    assert compare.main(argv + ["--resume"]) == 0
    assert "finished earlier; skipped" in capsys.readouterr().out
    assert atomic.read_json(str(task)) == whole