"""foda_jax.runner.rundir.atomic: a replaced file is old or new, never half-written."""
from __future__ import annotations

import json
import os
import subprocess
import sys

from foda_jax.runner.rundir import atomic


def test_write_json_replaces_and_leaves_no_tmp(tmp_path):
    p = tmp_path / "x.json"
    atomic.write_json(str(p), {"a": 1})
    atomic.write_json(str(p), {"a": [2, 3]})
    assert json.loads(p.read_text()) == {"a": [2, 3]}
    assert os.listdir(tmp_path) == ["x.json"]


def test_failed_write_keeps_the_old_file(tmp_path):
    """Under a file-size limit the write fails (EFBIG); the old file and no temporary remain."""
    p = tmp_path / "x.txt"
    p.write_text("old")
    code = ("import resource, sys; from foda_jax.runner.rundir import atomic\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000))\n"
            "try:\n    atomic.write_text(sys.argv[1], 'y' * 5000)\n"
            "except OSError as e:\n    print(e.errno)\n")
    out = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, check=True,
                         env=dict(os.environ, PYTHONPATH=os.getcwd()))
    assert out.stdout.strip() == "27"  # EFBIG
    assert p.read_text() == "old" and os.listdir(tmp_path) == ["x.txt"]
