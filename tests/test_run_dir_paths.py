"""A run directory whose path is not UTF-8 is refused up front (real CLIs in subprocesses).

Checkpoints are written by tensorstore, which takes UTF-8 paths only; such a
path is refused in one line, exit 2, before anything is created, by
``foda-train`` (fresh and ``--resume``) and by the comparison suite
(docs/runs.md, "Input validation").
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
from test_compare_faults import ROOT, TINY
from test_faults import BASE, ENV, one_line

CASES = {
    "train": ["foda_jax.train", *BASE, "--steps", "200", "--run-dir"],
    "resume": ["foda_jax.train", "--no-progress", "--resume"],
    "compare": ["foda_jax.compare", *TINY, "--run-dir"],
}


@pytest.mark.skipif(sys.platform == "darwin", reason="macOS file systems refuse such names themselves")
def test_a_non_utf8_run_dir_is_refused_in_one_line(tmp_path):
    bad = {name: os.path.join(os.fsencode(tmp_path), name.encode() + b"\xff") for name in CASES}
    procs = {name: subprocess.Popen([os.fsencode(sys.executable), b"-m", *map(os.fsencode, argv), bad[name]],
                                    cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for name, argv in CASES.items()}
    for name, p in procs.items():
        out, err = p.communicate(timeout=300)
        flag = "--resume" if name == "resume" else "--run-dir"
        one_line(err.decode("utf-8", "replace"), p.returncode, 2, f"{flag} ", f"{name}\\xff",
                 "not valid UTF-8")
    assert os.listdir(tmp_path) == [], "a refused run created files"
