"""Fault injection against the real CLI (``python -m foda_jax.train`` in subprocesses).

Every case is a black-box run on tiny pendulum settings: damaged checkpoint
metadata, two writers, a damaged run_info.json, a kill between the final
checkpoint and summary.json, a kill before the first checkpoint (signals,
file-size and address-space limits and bad flags: tests/test_faults_limits.py).
Each asserts the exit code, the one line the CLI prints, and that nothing was
lost: where the run goes on, its metrics.csv and final state (the CRC32 of
every state leaf, recorded in the final checkpoint's metadata) equal those of
one uninterrupted reference run, bit for bit (CPU).

The promises tested here are listed in docs/runs.md ("Faults").
"""
from __future__ import annotations

import json
import os
import shutil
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


def resume_equals(d, ref):
    """The stopped run ``d`` left no lock, and ``--resume`` to STEPS ends as the reference ``ref`` did."""
    assert not (d / "writer.lock").exists()
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress")
    assert rc == 0, err[-3000:]
    assert_same_run(d, ref)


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
