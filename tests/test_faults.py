"""Fault injection against the real CLI (``python -m foda_jax.train`` in subprocesses).

Every case is a black-box run on tiny pendulum settings: damaged checkpoint
metadata, two writers, a damaged run_info.json, a kill between the final
checkpoint and summary.json, a kill before the first checkpoint, SIGTERM and
SIGINT, a file-size limit during a save and on TensorBoard events, an address-space limit, and bad
flags. Each asserts the exit code, the one line the CLI prints, and that
nothing was lost: where the run goes on, its metrics.csv and final state
(the CRC32 of every state leaf, recorded in the final checkpoint's metadata)
equal those of one uninterrupted reference run, bit for bit (CPU).

The promises tested here are listed in docs/runs.md ("Faults").
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time

import pytest
from conftest import shared_dir
from test_cli_errors import snapshot

STEPS, HALF = 600, 400  # checkpoints every 200 env steps: the half run has 200 and 400
# The configuration of tests/test_checkpoint.py: the same programs, compiled once (conftest's cache).
BASE = ["--env", "pendulum", "--method", "foda", "--num-seeds", "2", "--hidden", "16,16",
        "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
        "--chunk-steps", "100", "--eval-every", "200", "--checkpoint-every", "200",
        "--eval-episodes", "2", "--keep", "3", "--no-progress"]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")
TIMEOUT = 300


def start(args, preexec=None) -> subprocess.Popen:
    """The CLI with ``args`` in a subprocess (stdout and stderr captured as text)."""
    return subprocess.Popen([sys.executable, "-m", "foda_jax.train", *map(str, args)], env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=preexec)


def finish(proc: subprocess.Popen):
    """(exit code, stdout, stderr) of a started CLI."""
    out, err = proc.communicate(timeout=TIMEOUT)
    return proc.returncode, out, err


def cli(*args, preexec=None):
    """Run the CLI to its end: (exit code, stdout, stderr)."""
    return finish(start(args, preexec))


def one_line(err: str, rc: int, want_rc: int, *words: str) -> str:
    """Assert exit code ``want_rc`` and exactly one stderr line containing every word; return it."""
    lines = err.strip().splitlines()
    assert rc == want_rc, (rc, err[-3000:])
    assert len(lines) == 1, err[-3000:]
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def meta(run_dir, step: int) -> dict:
    """The JSON metadata of checkpoint ``step`` (orbax's ``meta/metadata`` file)."""
    with open(os.path.join(run_dir, "checkpoints", str(step), "meta", "metadata")) as f:
        return json.load(f)


def steps_of(run_dir) -> list:
    """Env steps of the finished checkpoints of ``run_dir``."""
    return sorted(int(n) for n in os.listdir(os.path.join(run_dir, "checkpoints")) if n.isdigit())


def read(path) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def assert_same_run(run_dir, reference):
    """metrics.csv byte-identical, and the final checkpoint's state leaves CRC-identical, to ``reference``."""
    assert read(os.path.join(run_dir, "metrics.csv")) == read(os.path.join(reference, "metrics.csv"))
    assert steps_of(run_dir)[-1] == STEPS
    got, want = meta(run_dir, STEPS), meta(reference, STEPS)
    assert got["checksums"] == want["checksums"] and got["env_steps"] == want["env_steps"]


def _make_runs(root):
    procs = [start(BASE + ["--steps", STEPS, "--run-dir", root / "reference"]),
             start(BASE + ["--steps", HALF, "--run-dir", root / "half"])]
    for p in procs:
        rc, _, err = finish(p)
        assert rc == 0, err[-3000:]


def made_runs(tmp_path_factory):
    """(reference, half): an uninterrupted STEPS-step run and a HALF-step run of the same config,
    made side by side once per session (tests/test_resume_and_evaluate_edges.py reads ``half`` too)."""
    root = shared_dir(tmp_path_factory, "faults", _make_runs)
    return root / "reference", root / "half"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(reference, half); tests copy ``half`` and continue it with ``--resume ... --steps STEPS``."""
    ref, half = made_runs(tmp_path_factory)
    assert steps_of(half) == [200, 400] and not os.path.exists(half / "writer.lock")
    return ref, half


def copy(src, tmp_path, name="run"):
    """A copy of run directory ``src`` under ``tmp_path``."""
    return shutil.copytree(src, tmp_path / name)


# --- data that must never be lost or corrupted --------------------------------------------------
@pytest.mark.parametrize("edit", [("\"gamma\": 0.99", "\"gamma\": 0.98"), ("\"bytes\": ", "\"bytes\": 1")])
def test_edited_metadata_is_refused_and_earlier_checkpoint_offered(runs, tmp_path, edit):
    ref, half = runs
    d = copy(half, tmp_path)
    path = d / "checkpoints" / str(HALF) / "meta" / "metadata"
    text = path.read_text()
    assert edit[0] in text
    path.write_text(text.replace(edit[0], edit[1], 1))
    before = snapshot(d)
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    one_line(err, rc, 2, f"checkpoint {HALF}", "fails its checksum", "--resume-step 200")
    assert snapshot(d) == before, "a refused resume changed the run directory"
    rc, _, err = cli("--resume", d, "--resume-step", 200, "--steps", STEPS, "--no-progress")
    assert rc == 0, err[-3000:]
    assert_same_run(d, ref)


def test_changed_metrics_csv_is_refused(runs, tmp_path):
    """A byte of metrics.csv changed before the length the checkpoint recorded: refused, not cut."""
    _, half = runs
    d = copy(half, tmp_path)
    data = bytearray((d / "metrics.csv").read_bytes())
    i = data.index(b"\n") + 1  # the first data row starts with its run index, 0
    data[i:i + 1] = b"7"
    (d / "metrics.csv").write_bytes(bytes(data))
    before = snapshot(d)
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    one_line(err, rc, 2, f"metrics.csv differs from what checkpoint {HALF} recorded")
    assert snapshot(d) == before


def test_one_writer_per_run_dir(runs, tmp_path):
    """A second fresh run and a --resume are refused while a run writes; the first is not disturbed."""
    ref, _ = runs
    d = tmp_path / "run"
    first = start(BASE + ["--steps", STEPS, "--run-dir", d])
    deadline = time.time() + TIMEOUT
    while not (d / "writer.lock").exists():
        assert first.poll() is None and time.time() < deadline, "the run never took its lock"
        time.sleep(0.05)
    second, resume = start(BASE + ["--steps", STEPS, "--run-dir", d]), start(["--resume", d, "--no-progress"])
    for p in (second, resume):
        rc, _, err = finish(p)
        one_line(err, rc, 2, "is being written by pid", str(first.pid))
    rc, _, err = finish(first)
    assert rc == 0, err[-3000:]
    assert not (d / "writer.lock").exists(), "the lock outlived its run"
    assert_same_run(d, ref)


def test_stale_lock_and_truncated_run_info_are_repaired(runs, tmp_path):
    """A dead writer's lock is taken over and a half-written run_info.json is rebuilt from the
    checkpoint (the damaged one kept aside); the resumed run equals an uninterrupted one."""
    ref, half = runs
    d = copy(half, tmp_path)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (d / "writer.lock").write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename, "boot_id": "",
                                               "process_start": None, "time": "then", "argv": ["old"]}))
    info = (d / "run_info.json").read_bytes()
    (d / "run_info.json").write_bytes(info[:100])
    rc, out, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    assert rc == 0, err[-3000:]
    text = out + err
    assert f"took over the stale lock of pid {dead.pid}" in text
    assert "run_info.json" in text and "rebuilt" in text
    repaired = json.loads((d / "run_info.json").read_text())
    original = json.loads(info)
    assert repaired["config"] == original["config"] and repaired["labels"] == original["labels"]
    assert len(repaired["resumes"]) == 1 and repaired["resumes"][0]["from_env_step"] == HALF
    assert [p.read_bytes() for p in d.glob("run_info.json.damaged*")] == [info[:100]]
    assert not (d / "writer.lock").exists()
    assert_same_run(d, ref)


def test_lock_of_another_host_is_refused(runs, tmp_path):
    _, half = runs
    d = copy(half, tmp_path)
    (d / "writer.lock").write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "time": "then"}))
    before = snapshot(d)
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    one_line(err, rc, 2, "host elsewhere.example", f"delete {d / 'writer.lock'}")
    assert snapshot(d) == before


def test_finishing_is_idempotent(runs, tmp_path):
    """Killed after the final checkpoint, before summary.json: the resume writes summary.json."""
    ref, _ = runs
    d = copy(ref, tmp_path)
    os.remove(d / "summary.json")
    rc, out, err = cli("--resume", d, "--no-progress")
    assert rc == 0 and err.strip() == "", err[-3000:]
    assert "complete" in out and "summary.json" in out
    got, want = json.loads((d / "summary.json").read_text()), json.loads((ref / "summary.json").read_text())
    assert got["final_eval"] == want["final_eval"] and got["labels"] == want["labels"]
    assert read(d / "metrics.csv") == read(ref / "metrics.csv")
    rc, out, _ = cli("--resume", d, "--no-progress")  # and a complete run with its summary is left alone
    assert rc == 0 and "nothing to do" in out


def test_killed_before_first_checkpoint_restarts_from_zero(runs, tmp_path):
    ref, _ = runs
    d = tmp_path / "run"
    p = start(BASE + ["--steps", STEPS, "--checkpoint-every", 0, "--run-dir", d])
    deadline = time.time() + TIMEOUT
    while not (d / "metrics.csv").exists() or (d / "checkpoints" / str(STEPS)).exists():
        assert p.poll() is None and time.time() < deadline, "the run ended before it could be killed"
        time.sleep(0.05)
    p.kill()
    p.communicate()
    assert steps_of(d) == []
    rc, out, err = cli("--resume", d, "--no-progress")
    assert rc == 0, err[-3000:]
    assert "no checkpoint yet; restarting from env step 0" in out
    assert list((d / "discarded").glob("*/metrics.csv")), "the partial metrics.csv was not kept aside"
    assert read(d / "metrics.csv") == read(ref / "metrics.csv")
    assert meta(d, STEPS)["checksums"] == meta(ref, STEPS)["checksums"]


# --- signals -----------------------------------------------------------------------------------
def _signal_mid_run(d, signum, times=1, *flags):
    """Start a long run in ``d``, send ``signum`` ``times`` once it has logged a chunk; (rc, out, err)."""
    p = start(BASE + ["--steps", 4 * STEPS, "--run-dir", d, *flags])
    deadline = time.time() + TIMEOUT
    while not (d / "metrics.csv").exists():
        assert p.poll() is None and time.time() < deadline, "the run ended before the signal"
        time.sleep(0.02)
    for _ in range(times):
        p.send_signal(signum)
    return finish(p)


@pytest.mark.parametrize("signum, code, save_after", [(signal.SIGTERM, 143, 0), (signal.SIGINT, 130, 600)])
def test_signal_stops_then_resume_is_bit_identical(runs, tmp_path, signum, code, save_after):
    """The run stops at the end of its chunk; with --save-on-stop-after 0 it always saves there, with
    600 s it keeps a checkpoint younger than that instead. Either way the resume loses nothing."""
    ref, _ = runs
    d = tmp_path / "run"
    rc, _, err = _signal_mid_run(d, signum, 1, "--save-on-stop-after", save_after)
    name = signal.Signals(signum).name
    line = one_line(err, rc, code, f"stopped by {name} after env step", "continue with --resume")
    at = int(line.split("after env step ")[1].split(";")[0])
    assert at < STEPS, "stopped too late for this test"
    if save_after == 0 or "saved a checkpoint" in line:
        assert f"saved a checkpoint at env step {at}" in line and steps_of(d)[-1] == at
    else:
        kept = int(line.split("kept the recent checkpoint at env step ")[1].split(",")[0])
        assert kept < at and steps_of(d)[-1] == kept
    assert not (d / "writer.lock").exists()
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    assert rc == 0, err[-3000:]
    assert_same_run(d, ref)


def test_second_signal_exits_at_once(tmp_path):
    """The first SIGTERM is acknowledged on stdout; a second one, sent then, ends the process at once."""
    d = tmp_path / "run"
    p = start(BASE + ["--steps", 4 * STEPS, "--run-dir", d, "--save-on-stop-after", 0])
    deadline = time.time() + TIMEOUT
    while not (d / "metrics.csv").exists():
        assert p.poll() is None and time.time() < deadline, "the run ended before the signal"
        time.sleep(0.02)
    p.send_signal(signal.SIGTERM)
    seen = ""
    while "SIGTERM: stopping after this chunk" not in seen:
        line = p.stdout.readline()
        assert line, "no acknowledgement of the first signal"
        seen += line
    p.send_signal(signal.SIGTERM)
    rc, _, err = finish(p)
    one_line(err, rc, 143, "SIGTERM again: exited at once, nothing saved")
    assert not (d / "writer.lock").exists(), "the lock outlived its run"


# --- the machine refuses ------------------------------------------------------------------------
def _file_size_limit(n: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))


def test_file_size_limit_during_a_save(runs, tmp_path):
    """The save at STEPS hits a file-size limit: one line, exit 4, no tmp dir, earlier checkpoints intact."""
    ref, half = runs
    d = copy(half, tmp_path)
    kept = snapshot(d / "checkpoints")
    # its own copy of the compilation cache: JAX's cache writes are not atomic, and under the limit
    # they leave truncated entries that would make later runs warn and compile again
    cache = shutil.copytree(ENV["JAX_COMPILATION_CACHE_DIR"], tmp_path / "xla")
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress", "--compile-cache", cache,
                     preexec=_file_size_limit(20_000))
    one_line(err, rc, 4, f"checkpoint {STEPS}", "file too large")
    after = snapshot(d / "checkpoints")
    assert after == kept, ("a failed save left or changed files in checkpoints/",
                           sorted(set(after) ^ set(kept)), [k for k in kept if after.get(k) != kept[k]])
    assert not (d / "writer.lock").exists()
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    assert rc == 0, err[-3000:]
    assert_same_run(d, ref)


def test_file_size_limit_outside_a_save(tmp_path):
    """run_info.json cannot be written: one line, exit 4, no half-written file left behind."""
    d = tmp_path / "run"
    cache = shutil.copytree(ENV["JAX_COMPILATION_CACHE_DIR"], tmp_path / "xla")
    rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", d, "--compile-cache", cache,
                     preexec=_file_size_limit(1_000))
    one_line(err, rc, 4, "file too large")
    assert os.listdir(d) == [], os.listdir(d)


def _file_size_limit_xfsz_ignored(n: int):
    """A preexec_fn: file-size limit ``n`` bytes, SIGXFSZ ignored (a write past it fails with EFBIG)."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))
    return limit


def test_tensorboard_write_failure_exits_4(runs, tmp_path):
    """The TensorBoard events hit a file-size limit mid-run: one line, exit 4 within a bounded
    time (tensorboardX's writer thread used to die of it and leave training blocked for good,
    lock held), the earlier checkpoints intact; --resume then finishes the run bit-identically."""
    ref, half = runs
    d = copy(half, tmp_path)
    kept = snapshot(d / "checkpoints")
    cache = shutil.copytree(ENV["JAX_COMPILATION_CACHE_DIR"], tmp_path / "xla")
    # no save before the end (never reached): each run's events file (about 1.5 kB a chunk) passes
    # 16 kB after some 10 chunks, while metrics.csv (2 rows of 0.5 kB a chunk) stays below it
    argv = [sys.executable, "-m", "foda_jax.train", "--resume", str(d), "--steps", str(4 * STEPS),
            "--checkpoint-every", "0", "--no-progress", "--compile-cache", str(cache)]
    p = subprocess.run(argv, env=ENV, text=True, capture_output=True, timeout=180,
                       preexec_fn=_file_size_limit_xfsz_ignored(16_000))
    one_line(p.stderr, p.returncode, 4, "TensorBoard", "file too large")
    assert snapshot(d / "checkpoints") == kept
    assert not (d / "writer.lock").exists()
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    assert rc == 0, err[-3000:]
    assert_same_run(d, ref)


def test_address_space_limit_is_refused_before_allocating(tmp_path):
    """Buffers that fit physical RAM but not ``ulimit -v`` (with a save's host copy) are refused up front."""
    limit = 4 << 30
    rc, _, err = cli(*BASE, "--num-seeds", 1, "--buffer-size", 30_000_000, "--steps", STEPS,
                     "--run-dir", tmp_path / "run", preexec=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)))
    one_line(err, rc, 2, "replay buffers need", "ulimit -v")
    assert not (tmp_path / "run").exists()


# --- bad input: one line, exit 2, nothing written ---------------------------------------------------
def bad_inputs(tmp_path, half_copy):
    """(name, argv, words the error line must contain)."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    fresh = BASE + ["--steps", STEPS, "--run-dir", tmp_path / "never"]
    return [
        ("steps", fresh + ["--steps", "abc"], ["--steps", "integer", "'abc'"]),
        ("gamma", fresh + ["--gamma", "x"], ["--gamma", "number", "'x'"]),
        ("hidden", fresh + ["--hidden", "a,b"], ["--hidden", "integers", "'a,b'"]),
        ("ups-inf", fresh + ["--updates-per-step", "inf"], ["--updates-per-step", "finite", "inf"]),
        ("ups-nan", fresh + ["--updates-per-step", "nan"], ["--updates-per-step", "finite", "nan"]),
        ("seed", fresh + ["--seed", "99999999999"], ["--seed", "99999999999"]),
        ("eta0-empty", fresh + ["--eta0", ",,"], ["--eta0", "',,'"]),
        ("eta0-inf", fresh + ["--eta0", "inf"], ["--eta0", "finite", "inf"]),
        ("eta0-dup", fresh + ["--eta0", "5,5"], ["--eta0", "twice"]),
        ("temp-dup", fresh + ["--lfiw-temp", "2,2"], ["--lfiw-temp", "twice"]),
        ("actor-lr", fresh + ["--actor-lr", "-0.001"], ["--actor-lr", "-0.001"]),
        ("critic-lr", fresh + ["--critic-lr", "0"], ["--critic-lr", "0"]),
        ("dir-is-file", BASE + ["--run-dir", a_file], ["--run-dir", str(a_file)]),
        ("dir-under-file", BASE + ["--run-dir", a_file / "sub"], ["--run-dir", str(a_file / "sub")]),
        ("devices", ["--resume", half_copy, "--steps", STEPS, "--devices", 4, "--no-progress"],
         ["--devices 4"]),
    ]


def test_bad_inputs(runs, tmp_path):
    _, half = runs
    d = copy(half, tmp_path, "half")
    before = snapshot(d)
    cases = bad_inputs(tmp_path, d)
    for i in range(0, len(cases), 4):  # a few at a time: each costs seconds of imports
        group = cases[i:i + 4]
        procs = [start(argv) for _, argv, _ in group]
        for (name, _, words), p in zip(group, procs):
            rc, _, err = finish(p)
            line = one_line(err, rc, 2, *words)
            assert line.startswith("error: "), (name, line)
    assert snapshot(d) == before, "a refused resume changed the run directory"
    assert not (tmp_path / "never").exists(), "a refused fresh run created its run directory"


def test_unwritable_run_dir(tmp_path):
    """A run dir that cannot be created: one line, exit 2. In a read-only directory; as root,
    who writes into those, under sysfs, where nobody may create a directory."""
    if os.geteuid() == 0:
        if not os.path.isdir("/sys/kernel"):
            pytest.skip("root writes into read-only directories, and there is no sysfs")
        rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", "/sys/foda_jax_unwritable/run")
        one_line(err, rc, 2, "--run-dir", "cannot create it")
        assert not os.path.exists("/sys/foda_jax_unwritable")
        return
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", ro / "run")
        one_line(err, rc, 2, "--run-dir", "ermission denied")
    finally:
        ro.chmod(0o755)
