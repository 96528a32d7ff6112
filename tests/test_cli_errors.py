"""Bad input to the real CLI (``python -m foda_jax.train``): one line on stderr, exit 2.

The subprocesses are started together and awaited together (each costs a
few seconds of imports), so the file stays fast. The resume cases run
against a real run directory and must leave it byte-for-byte unchanged.
"""
from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import pytest

from foda_jax import cli
from foda_jax.config import ConfigError

# The tiny configuration of tests/test_checkpoint.py (same program: compiled once).
BASE = ["--env", "pendulum", "--method", "foda", "--num-seeds", "2", "--hidden", "16,16",
        "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
        "--chunk-steps", "100", "--eval-every", "200", "--checkpoint-every", "200",
        "--eval-episodes", "2", "--keep", "3", "--no-progress"]


def snapshot(root) -> dict:
    """relative path -> sha256 (None for directories) of everything under root."""
    out = {}
    for d, dirs, files in os.walk(root):
        out.update({os.path.relpath(os.path.join(d, n), root): None for n in dirs})
        for n in files:
            with open(os.path.join(d, n), "rb") as f:
                out[os.path.relpath(os.path.join(d, n), root)] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A real, finished 200-step run directory (two checkpoints: 100 is not one, 200 is)."""
    d = tmp_path_factory.mktemp("cli") / "run"
    assert cli.main(BASE + ["--steps", "200", "--checkpoint-every", "100", "--run-dir", str(d)]) == 0
    return d


def dirs(tmp):
    """A plain directory and one with a foreign checkpoints/ folder."""
    plain, foreign = tmp / "not_a_run", tmp / "foreign"
    plain.mkdir()
    (plain / "notes.txt").write_text("hello")
    (foreign / "checkpoints" / "5").mkdir(parents=True)
    (foreign / "checkpoints" / "5" / "blob").write_bytes(os.urandom(64))
    return plain, foreign


def subprocess_cases(run_dir, tmp):
    """(name, argv, text the error line must contain), run through ``python -m foda_jax.train``."""
    plain, _ = dirs(tmp)
    fresh = ["--steps", "200", "--no-progress", "--run-dir", str(tmp / "never")]
    return [
        ("env", ["--env=nope"] + fresh, "built-in: pendulum, pointmass; Brax: ant"),
        ("method", ["--method=nope"] + fresh, "unknown method 'nope'; valid: sac, lfiw, foda"),
        ("batch0", ["--batch-size=0"] + fresh, "batch_size must be positive, got 0"),
        ("batch>buffer", ["--batch-size=2000", "--buffer-size=1000"] + fresh,
         "batch_size 2000 exceeds buffer_size 1000"),
        ("fast>buffer", ["--fast-size=2000", "--buffer-size=1000"] + fresh,
         "fast_size 2000 exceeds buffer_size 1000"),
        # 2e9 slots x 66 B x 64 runs = 8.4 TB: refused before anything is allocated
        ("memory", ["--buffer-size=2000000000", "--num-seeds=64"] + fresh, "replay buffers need "),
        ("not-a-run", ["--resume", str(plain)], "is not a foda_jax run directory"),
        ("hidden", ["--resume", str(run_dir), "--hidden=32,32"],
         "cannot change hidden (saved (16, 16), given (32, 32))"),
    ]


def in_process_cases(run_dir, tmp):
    """More bad inputs, through ``cli.main`` in this process (same code path, no start-up cost)."""
    _, foreign = dirs(tmp)
    fresh = ["--steps", "200", "--no-progress", "--run-dir", str(tmp / "never")]
    r = ["--resume", str(run_dir), "--no-progress"]
    (tmp / "a_file").write_text("not a directory")
    return [
        ("cache", ["--compile-cache", str(tmp / "a_file" / "xla")] + fresh, "cannot create it"),
        ("hidden0", ["--hidden=0,16"] + fresh, "hidden sizes must be positive"),
        ("steps0", ["--steps=0", "--run-dir", str(tmp / "never")], "total_steps must be positive"),
        ("eval0", ["--eval-every=0"] + fresh, "--eval-every must be positive"),
        ("keep0", ["--keep=0"] + fresh, "--keep must be >= 1"),
        ("workers", ["--host-workers=-1"] + fresh, "--host-workers must be >= 0"),
        ("seeds0", ["--num-seeds=0"] + fresh, "--num-seeds must be positive, got 0"),
        ("per-mixed", ["--method=sac,per"] + fresh, "method 'per' changes sampling"),
        ("duplicate", ["--method=sac,sac"] + fresh, "duplicate methods in sac,sac"),
        ("existing", BASE + ["--steps", "200", "--run-dir", str(run_dir)], "already holds a run"),
        ("missing", ["--resume", str(tmp / "nowhere")], "does not exist"),
        ("foreign", ["--resume", str(foreign)], "no readable foda_jax metadata"),
        ("step-alone", ["--resume-step=100"] + fresh, "--resume-step needs --resume"),
        ("buffer", r + ["--buffer-size=2000", "--steps=400"], "cannot change buffer_size"),
        ("seeds", r + ["--num-seeds=3", "--steps=400"], "cannot change the set of runs"),
        ("env-resume", r + ["--env=pointmass"], "cannot change env"),
        ("lr", r + ["--critic-lr=0.1", "--steps=400"], "cannot change critic_lr"),
        ("bf16-resume", r + ["--matmul-dtype=bfloat16", "--steps=400"], "cannot change matmul_dtype"),
        ("run-dir", r + ["--run-dir", str(tmp / "elsewhere")], "--run-dir cannot be given with --resume"),
        ("shorter", r + ["--steps=100"], "--steps 100 is below the checkpoint's env step 200"),
        ("chunk", r + ["--steps=400", "--chunk-steps=300"], "--chunk-steps 300 does not divide"),
        ("step", r + ["--resume-step=150"], "has no checkpoint at env step 150; it has 100, 200"),
    ]


def check(name, rc, err, want):
    """Exit code 2 and exactly one stderr line, "error: ...", containing ``want``."""
    lines = err.strip().splitlines()
    assert rc == 2, (name, rc, err[-2000:])
    assert len(lines) == 1 and lines[0].startswith("error: "), (name, err[-2000:])
    assert want in lines[0], (name, lines[0])


def test_bad_inputs_real_cli(run_dir, tmp_path):
    before = snapshot(run_dir)
    todo = subprocess_cases(run_dir, tmp_path)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-m", "foda_jax.train", *argv], env=env, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _, argv, _ in todo]
    for (name, _, want), p in zip(todo, procs):
        _, err = p.communicate(timeout=300)
        check(name, p.returncode, err, want)
    assert snapshot(run_dir) == before, "a refused command changed the run directory"
    assert not (tmp_path / "never").exists(), "a refused fresh run created its run directory"


def test_bad_inputs_in_process(run_dir, tmp_path, capsys):
    before = snapshot(run_dir)
    for name, argv, want in in_process_cases(run_dir, tmp_path):
        capsys.readouterr()
        rc = cli.main(argv)
        check(name, rc, capsys.readouterr().err, want)
    assert snapshot(run_dir) == before, "a refused command changed the run directory"
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize("flag", ["--eta0=1e-50", "--eta0=5,1e-39", "--eta0=1e39", "--lfiw-temp=1e-50"])
def test_float32_cannot_hold_it(tmp_path, capsys, flag):
    """Positive in float64 but 0 or inf in float32 (the program's dtype), itself or as its inverse
    (the program holds 1/eta0): refused in one line, exit 2, before anything is written; the
    comparison suite refuses it too."""
    import warnings

    from foda_jax import compare

    fresh = ["--steps", "200", "--warmup", "100", "--no-progress", "--run-dir", str(tmp_path / "never")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning would be a second line on stderr
        check(flag, cli.main([flag] + fresh), capsys.readouterr().err, "float32")
        check(flag, compare.main(["--method=foda", flag] + fresh), capsys.readouterr().err, "float32")
    assert not (tmp_path / "never").exists()


def test_float32_extremes_that_it_holds_are_accepted():
    from foda_jax.config import hyper_for

    assert float(hyper_for("foda", eta0=1e-30).inv_eta0) == pytest.approx(1e30, rel=1e-6)
    assert float(hyper_for("lfiw", lfiw_temp=1e30).lfiw_temp) == pytest.approx(1e30, rel=1e-6)


def test_env_message_lists_valid_names(capsys):
    assert cli.main(["--env=nope"]) == 2
    line = capsys.readouterr().err.strip()
    assert "pendulum" in line and "pointmass" in line and "\n" not in line


def test_complete_run_resumes_to_nothing(run_dir, capsys):
    before = snapshot(run_dir)
    assert cli.main(["--resume", str(run_dir), "--no-progress"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert snapshot(run_dir) == before


@pytest.mark.parametrize("backend, flags, field, value", [
    ("gpu", [], "flat_adam", True), ("gpu", ["--no-flat-adam"], "flat_adam", False),
    ("cpu", [], "flat_adam", False), ("cpu", ["--flat-adam"], "flat_adam", True),
    ("gpu", [], "concurrent_kernels", True), ("gpu", ["--no-concurrent-kernels"], "concurrent_kernels", False),
    ("cpu", [], "concurrent_kernels", False), ("cpu", ["--concurrent-kernels"], "concurrent_kernels", True),
    ("cpu", [], "group_runs", True), ("cpu", ["--no-group-runs"], "group_runs", False),
    ("gpu", [], "group_runs", False), ("gpu", ["--group-runs"], "group_runs", True)])
def test_backend_defaults_flat_adam_on_a_gpu_group_runs_on_the_cpu(monkeypatch, backend, flags, field, value):
    import jax

    from foda_jax import flags as flag_mod

    monkeypatch.setattr(jax, "default_backend", lambda: backend)
    assert getattr(flag_mod.layout_from_args(cli.parser().parse_args(BASE + flags)), field) is value


def test_a_removed_flag_is_a_usage_error_and_a_saved_command_line_drops_it(capsys):
    """--merge-rows and --critics-apart are gone: given, argparse refuses them (exit 2); a saved
    command line that holds one (an older run's, re-parsed by --resume) parses without it."""
    from foda_jax import flags

    for gone in ("--merge-rows", "--no-merge-rows", "--critics-apart", "--no-critics-apart"):
        with pytest.raises(SystemExit) as e:
            cli.parser().parse_args(BASE + [gone])
        assert e.value.code == 2 and f"unrecognized arguments: {gone}" in capsys.readouterr().err
        assert vars(cli.parser().parse_args(flags.without_removed_flags(BASE + [gone]))) == vars(
            cli.parser().parse_args(BASE))


def test_resume_on_a_gpu_keeps_the_saved_flat_adam(run_dir, capsys, monkeypatch):
    """A run made on the CPU (per-leaf Adam) resumes on a GPU as it was made, and refuses --flat-adam."""
    before = snapshot(run_dir)
    import jax

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    for flags in ([], ["--no-flat-adam"]):
        assert cli.main(["--resume", str(run_dir), "--no-progress"] + flags) == 0
        assert "nothing to do" in capsys.readouterr().out
    check("flat-resume", cli.main(["--resume", str(run_dir), "--flat-adam", "--no-progress"]),
          capsys.readouterr().err, "cannot change flat_adam (--flat-adam; saved False, given True)")
    assert snapshot(run_dir) == before


def test_resume_decides_concurrent_kernels_again(monkeypatch):
    """A run saved on the CPU (off) resumes on a GPU with the GPU's default, or the flag given;
    the fields whose rounding differs keep the saved value (a flag that changes one: refused);
    train_metrics is the flag's, else the saved one."""
    import jax

    from foda_jax import flags as flag_mod
    from foda_jax import layout as layouts

    saved = flag_mod.layout_from_args(cli.parser().parse_args(BASE + ["--train-metrics", "last"]))
    assert saved.concurrent_kernels is False
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    meta = {"argv": BASE, "layout": layouts.to_dict(saved)}
    assert cli.resumed_layout(meta, {}).concurrent_kernels is True
    assert cli.resumed_layout(meta, {"concurrent_kernels": False}).concurrent_kernels is False
    assert cli.resumed_layout(meta, {}).flat_adam is False  # the fields that change rounding: kept
    assert saved.group_runs is True  # the CPU's; kept on the GPU (another layout rounds otherwise)
    assert cli.resumed_layout(meta, {}).group_runs is True
    assert cli.resumed_layout(meta, {"group_runs": True}).group_runs is True
    with pytest.raises(ConfigError, match="cannot change group_runs"):
        cli.resumed_layout(meta, {"group_runs": False})
    assert cli.resumed_layout(meta, {}).train_metrics == "last"
    assert cli.resumed_layout(meta, {"train_metrics": "mean"}).train_metrics == "mean"
    old = {"config": {**layouts.to_dict(saved), "env": "pendulum"}}  # an older foda_jax's: in its config
    assert cli.resumed_layout(old, {}) == cli.resumed_layout(meta, {})


def test_compile_cache_flag(tmp_path):
    import jax

    from foda_jax.runner import compile_cache

    before = jax.config.jax_compilation_cache_dir
    try:
        assert compile_cache.enable("off") is None and jax.config.jax_compilation_cache_dir == before
        d = compile_cache.enable(str(tmp_path / "xla"))
        assert d == str(tmp_path / "xla") and os.path.isdir(d) and jax.config.jax_compilation_cache_dir == d
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_a_saved_config_with_two_critic_networks_is_refused_in_one_line():
    """The twin critics have one layout (the member-axis ensemble): a saved config that held it
    (critics_apart False) loads, one with two critic networks (another parameter tree) is refused."""
    from foda_jax.runner.rundir import checkpoint
    from foda_jax.runner.rundir.runinfo import config_dict

    d = config_dict(cli.config_from_args(cli.parser().parse_args(BASE)))
    assert checkpoint.config_from_dict({**d, "critics_apart": False}) == checkpoint.config_from_dict(d)
    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.config_from_dict({**d, "critics_apart": True})
    assert str(e.value) == ("checkpoint config holds critics_apart=True, a setting this foda_jax no longer has "
                            "(it runs as critics_apart=False); start a fresh run")
