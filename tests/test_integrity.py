"""foda_jax.runner.rundir.integrity and .repair: sealed metadata, rebuilt run_info.json and summary.json."""
from __future__ import annotations

import json
import os

from foda_jax.runner.rundir import integrity, repair


def test_seal_catches_one_changed_byte():
    meta = integrity.seal({"config": {"gamma": 0.99}, "metrics": {"bytes": 2722, "rows": 6}, "env_steps": 400})
    assert integrity.verify(meta) is None
    assert integrity.verify(json.loads(json.dumps(meta))) is None  # survives a JSON round trip
    assert "checksum" in integrity.verify({**meta, "config": {"gamma": 0.98}})
    assert "checksum" in integrity.verify({**meta, "metrics": {"bytes": 1000, "rows": 6}})
    assert "no meta_sha256" in integrity.verify({"env_steps": 400})


def test_prefix_crc(tmp_path):
    p = tmp_path / "m.csv"
    p.write_bytes(b"a,b\n1,2\n")
    assert integrity.prefix_crc(str(p), 4) == integrity.prefix_crc(str(p), 4)
    assert integrity.prefix_crc(str(p), 4) != integrity.prefix_crc(str(p), 8)
    assert integrity.prefix_crc(str(p), 100) is None
    assert integrity.prefix_crc(str(tmp_path / "absent"), 0) == 0


def test_rebuild_run_info_keeps_the_damaged_file(tmp_path):
    (tmp_path / "run_info.json").write_text('{"config": {"ga')
    problem = repair.check_run_info(str(tmp_path))
    assert problem.startswith("is unreadable")
    meta = {"config": {"gamma": 0.99, "method": "sac", "learners": ["disc", "value"]},
            "labels": [{"method": "sac", "seed": 0}, {"method": "foda", "seed": 0}], "options": {"keep": 3},
            "argv": ["--steps", "9"]}
    note = repair.rebuild_run_info(str(tmp_path), meta, 400, problem)
    assert "rebuilt it from checkpoint 400" in note and "\n" not in note
    info = json.loads((tmp_path / "run_info.json").read_text())
    assert info["config"] == meta["config"] and info["argv"][1:] == ["--steps", "9"] and info["resumes"] == []
    assert [(r["name"], r["learners"], r.get("eta0")) for r in info["runs"]] == [
        ("sac_seed0", [], None), ("foda_seed0", ["disc", "value"], 10.0)]  # each run's own record
    damaged = [n for n in os.listdir(tmp_path) if n.startswith("run_info.json.damaged-")]
    assert len(damaged) == 1 and (tmp_path / damaged[0]).read_text() == '{"config": {"ga'
    assert repair.check_run_info(str(tmp_path)) is None


def test_summary_from_metrics(tmp_path):
    (tmp_path / "metrics.csv").write_text("run,seed,env_steps,eval_return\n0,0,200,-5.0\n1,1,200,-6.0\n"
                                          "0,0,400,-1.5\n1,1,400,-2.25\n")
    s = repair.summary_from_metrics(str(tmp_path), [{"seed": 0}, {"seed": 1}], 400)
    assert s["final_eval"] == [-1.5, -2.25] and s["labels"] == [{"seed": 0}, {"seed": 1}]


def test_set_aside_keeps_lock_and_discarded(tmp_path):
    for n in ("metrics.csv", "run_info.json", "writer.lock"):
        (tmp_path / n).write_text(n)
    (tmp_path / "tb").mkdir()
    (tmp_path / "discarded").mkdir()
    rel = repair.set_aside(str(tmp_path))
    assert sorted(os.listdir(tmp_path)) == ["discarded", "writer.lock"]
    assert sorted(os.listdir(tmp_path / rel)) == ["metrics.csv", "run_info.json", "tb"]
    assert repair.set_aside(str(tmp_path)) is None
