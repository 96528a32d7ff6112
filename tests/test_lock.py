"""foda_jax.runner.rundir.lock: one writer per run directory, stale locks taken over or explained."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from foda_jax.runner.rundir import lock


def test_second_writer_is_refused_then_admitted_after_release(tmp_path):
    first = lock.acquire(str(tmp_path), argv=["first"])
    owner = json.loads((tmp_path / lock.FILENAME).read_text())
    assert owner["pid"] == os.getpid() and owner["argv"] == ["first"]
    with pytest.raises(lock.LockError, match=f"is being written by pid {os.getpid()} on host"):
        lock.acquire(str(tmp_path))
    lock.refuse_if_held(str(tmp_path))  # this process's own lock is no obstacle to it
    first.release()
    assert not (tmp_path / lock.FILENAME).exists()
    first.release()  # idempotent
    with lock.acquire(str(tmp_path)):
        assert (tmp_path / lock.FILENAME).exists()
    assert not (tmp_path / lock.FILENAME).exists()


def test_lock_of_a_dead_process_is_taken_over_with_a_note(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()  # a pid that no longer runs
    stale = {**lock.owner_record(["old"]), "pid": child.pid, "process_start": None}
    (tmp_path / lock.FILENAME).write_text(json.dumps(stale))
    notes = []
    held = lock.acquire(str(tmp_path), note=notes.append)
    assert len(notes) == 1 and f"took over the stale lock of pid {child.pid}" in notes[0]
    assert json.loads((tmp_path / lock.FILENAME).read_text())["pid"] == os.getpid()
    held.release()


def test_reused_pid_and_reboot_count_as_stale(tmp_path):
    me = lock.owner_record()
    assert lock.is_alive(me) is True
    assert lock.is_alive({**me, "process_start": (me["process_start"] or 0) + 1}) is (me["process_start"] is None)
    assert lock.is_alive({**me, "boot_id": "another-boot"}) is (not me["boot_id"])


def test_lock_of_another_host_is_refused_with_how_to_clear_it(tmp_path):
    other = {**lock.owner_record(), "host": "elsewhere.example"}
    (tmp_path / lock.FILENAME).write_text(json.dumps(other))
    with pytest.raises(lock.LockError) as e:
        lock.acquire(str(tmp_path))
    msg = str(e.value)
    assert "host elsewhere.example" in msg and f"delete {tmp_path / lock.FILENAME}" in msg and "\n" not in msg
    assert json.loads((tmp_path / lock.FILENAME).read_text()) == other  # left alone


def test_unreadable_lock_is_refused(tmp_path):
    (tmp_path / lock.FILENAME).write_text("{half")
    with pytest.raises(lock.LockError, match="unreadable lock file"):
        lock.acquire(str(tmp_path))


def test_release_leaves_a_lock_that_is_no_longer_ours(tmp_path):
    held = lock.acquire(str(tmp_path))
    (tmp_path / lock.FILENAME).write_text(json.dumps({**held.record, "pid": 1}))
    held.release()
    assert (tmp_path / lock.FILENAME).exists()


def test_refuse_if_held_names_a_live_owner(tmp_path):
    parent = os.getppid()  # alive while this test runs
    owner = {**lock.owner_record(["other"]), "pid": parent, "process_start": lock.process_start(parent)}
    (tmp_path / lock.FILENAME).write_text(json.dumps(owner))
    with pytest.raises(lock.LockError, match=f"is being written by pid {parent} on host"):
        lock.refuse_if_held(str(tmp_path))
