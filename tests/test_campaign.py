"""The campaign: manifest, status, merge, rate projections and the page's statistics, on
small synthetic runs (no training)."""
import gzip
import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from experiments.campaign import manifest, page, status, store

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_manifest_lists_every_figure():
    by_fig = {f: [e for e in manifest.ENTRIES.values() if e.figure == f] for f in manifest.FIGURES}
    assert [e.task for e in by_fig["5"]] == list(manifest.DMC)
    assert [e.task for e in by_fig["6"]] == list(manifest.MUJOCO)
    assert [e.task for e in by_fig["7"]] == ["cheetah-run", "walker-run"]
    assert [e.task for e in by_fig["A1"]] == list(manifest.METAWORLD_TASKS)
    assert all(e.runs == 20 for e in manifest.ENTRIES.values())
    assert all(e.steps == 1_500_000 and e.metric == "eval_success" for e in by_fig["A1"])
    assert [v.method for v in by_fig["A1"][0].variants] == ["sac", "lfiw", "remern", "foda"]
    humanoid = manifest.entry("fig6-humanoid")
    assert [[v.name for v in p] for p in humanoid.program_variants()] == [["sac", "lfiw"], ["remert", "foda"]]
    assert all(e.programs == manifest.ONE_EACH for e in by_fig["A1"])  # MetaWorld: host CPU bound
    split = manifest.split_entries()
    assert len(split) == 2 and split[0].startswith("fig6-humanoid: 2 programs (sac+lfiw | remert+foda), as 20 Brax")
    assert split[1].startswith("figA1-stick-push, figA1-pick-place") and "4 programs (sac | lfiw | remern | foda)" in split[1]
    with pytest.raises(ValueError, match="unknown entry 'fig9-x'"):
        manifest.entry("fig9-x")


def test_fits_a_hold():
    assert status.fits_a_hold(None) == "-" and status.fits_a_hold({"minutes": [20.0, 27.9]}, 2) == "yes"
    assert status.fits_a_hold({"minutes": [75.0]}) == "no: split it (75 > 28 min)"
    assert status.fits_a_hold({"minutes": [41.0, 41.0]}, 2) == "no: a program needs 41 > 28 min"


def test_program_argv():
    e = manifest.entry("fig5-walker-run")
    argv = manifest.program_argv(e, e.variants, "OUT/p0", 20)
    assert "--method=sac,lfiw,remert,foda" in argv and "--steps=2000000" in argv and "--num-seeds=5" in argv
    assert set(manifest.SETTINGS) <= set(argv) and argv[-2:] == ["--max-minutes=20", "--run-dir=OUT/p0"]
    f7 = manifest.entry("fig7-cheetah-run")
    argv = manifest.program_argv(f7, f7.variants, "R", None)
    assert "--method=foda,foda-c,foda-v" in argv and "--eta0=5,15" in argv
    assert not any(a.startswith("--max-minutes") for a in argv)


def _runs(e, steps_by_run, metric="eval_return", value=None):
    """A metrics.csv frame (the loop's long log) for ``e``'s runs, evaluated every 100k up to
    ``steps_by_run[(variant name, seed)]`` (default: the horizon)."""
    rows = []
    for r, (v, s) in enumerate((v, s) for v in e.variants for s in range(manifest.SEEDS)):
        last = steps_by_run.get((v.name, s), e.steps)
        for step in range(100_000, last + 1, 100_000):
            score = value(v.name, s, step) if value else 100.0 + s
            variant = f"foda eta0={v.eta0:g}" if v.eta0 is not None else v.name
            rows.append({"run": r, "method": v.method, "seed": s, "eta0": v.eta0 or 10.0, "lfiw_temp": 5.0,
                         "variant": variant, "env_steps": step, metric: score, "critic_loss": 1.0})
    return pd.DataFrame(rows)


def _job(tmp_path, name, frame, timing=True):
    """A ``campaign run`` folder OUT/<name>/p0/<task>/ holding ``frame`` as metrics.csv."""
    e = manifest.entry(name)
    task_dir = tmp_path / "out" / name / "p0" / e.task
    task_dir.mkdir(parents=True)
    frame.to_csv(task_dir / "metrics.csv", index=False)
    if timing:
        pd.DataFrame({"env_steps": [10_000, 20_000, 30_000, 40_000], "chunk_s": [1.0, 60.0, 5.0, 5.0],
                      "env_steps_per_s": [2e5, 3e3, 40_000.0, 40_000.0],
                      "eval_s": [0.0, 0.0, 4.0, 0.0], "save_s": [0.0] * 4}).to_csv(task_dir / "timing.csv", index=False)
    (tmp_path / "out" / name / "device.json").write_text(json.dumps({"device": "NVIDIA H100 80GB HBM3"}))
    return str(tmp_path / "out" / name)


def test_merge_cuts_gzipped_runs_and_leaves_the_source(tmp_path):
    e = manifest.entry("fig5-walker-run")
    src = _job(tmp_path, e.name, _runs(e, {}))
    before = sorted(os.listdir(os.path.join(src, "p0", e.task)))
    results = str(tmp_path / "results")
    written = store.merge(src, e.name, results)
    assert sorted(os.listdir(os.path.join(src, "p0", e.task))) == before  # nothing written there
    runs = [w for w in written if w.endswith(".csv.gz")]
    assert len(runs) == 20 and any(w.endswith("p0/walker-run/foda_seed4.csv.gz") for w in runs)
    with gzip.open(runs[0], "rt") as f:
        assert f.readline().startswith("task,variant,method,seed")
    df = store.load_entry(results, e)
    assert len(df) == 20 * 20 and set(df["stem"]) == {"sac", "lfiw", "remert", "foda"}
    assert os.path.exists(os.path.join(results, e.name, "device.json"))
    with pytest.raises(FileNotFoundError, match="no p<k>/walker-run/"):
        store.merge(str(tmp_path), e.name, results)


def test_status_complete_partial_not_started(tmp_path):
    results = str(tmp_path / "results")
    walker, cheetah = manifest.entry("fig5-walker-run"), manifest.entry("fig7-cheetah-run")
    store.merge(_job(tmp_path, walker.name, _runs(walker, {})), walker.name, results)
    short = _runs(cheetah, {("foda-v", 3): 700_000})
    store.merge(_job(tmp_path, cheetah.name, short, timing=False), cheetah.name, results)
    rows = {r["entry"]: r for r in status.table(results)}
    assert rows["fig5-walker-run"]["state"] == "complete"
    assert rows["fig7-cheetah-run"]["state"] == "partial" and rows["fig7-cheetah-run"]["reached"] == 700_000
    assert rows["fig5-fish-swim"]["state"] == "not started"
    # stems of an eta0 sweep are matched: foda_eta0-5 and foda_eta0-15 are complete runs
    done = status.reached(store.load_entry(results, cheetah), cheetah)
    assert done["foda_eta0-5_seed0"] == 2_000_000 and done["foda-v_seed3"] == 700_000
    text = status.render(list(rows.values()))
    assert "| fig7-cheetah-run | 7 | 20 | 1 | partial (700,000 steps) |" in text


def test_costs_measured_and_projected(tmp_path):
    results = str(tmp_path / "results")
    walker = manifest.entry("fig5-walker-run")
    store.merge(_job(tmp_path, walker.name, _runs(walker, {})), walker.name, results)
    rate = status.timing_rate(os.path.join(results, walker.name, "p0", walker.task, "timing.csv"))
    assert rate == {"env_steps_per_s": 40_000.0, "first_chunk_s": 60.0, "eval_s": 4.0, "chunks": 4}
    # 20 runs x 2M steps at 40k env-steps/s, plus the compile and 20 evaluations of 4 s
    expected = (20 * 2_000_000 / 40_000 + 60 + 20 * 4) / 60
    rows = {r["entry"]: r for r in status.table(results)}
    assert rows["fig5-walker-run"]["cost"] == {"minutes": [pytest.approx(expected)], "basis": "measured (H100)"}
    assert rows["fig7-walker-run"]["cost"]["basis"] == "projected from its suite (H100)"
    assert rows["fig6-ant"]["cost"] is None and rows["figA1-sweep"]["cost"] is None
    timing = os.path.join(results, walker.name, "p0", walker.task, "timing.csv")
    rec = status.record_rate(results, "fig6-humanoid", 1, timing, "NVIDIA H200", "cmd")
    assert rec["runs"] == 10 and os.path.exists(os.path.join(results, "rates", "fig6-humanoid-p1-timing.csv"))
    cost = status.cost(manifest.entry("fig6-humanoid"), status.known_rates(results))
    assert cost["basis"] == "measured (H200)" and cost["minutes"][0] == pytest.approx(cost["minutes"][1])
    assert cost["minutes"][0] == pytest.approx((10 * 2_000_000 / 40_000 + 60 + 20 * 4) / 60)
    # a rate of another split (10 runs where the programs now hold 5) projects nothing
    ten = {"env_steps_per_s": 8_000.0, "first_chunk_s": 30.0, "eval_s": 2.0, "chunks": 9, "runs": 10}
    assert status.cost(manifest.entry("figA1-sweep"), {"figA1-sweep": {"0": ten}}) is None
    five = {**ten, "runs": 5}
    cost = status.cost(manifest.entry("figA1-sweep"), {"figA1-sweep": {"0": five}})
    assert cost["minutes"] == [pytest.approx((5 * 1_500_000 / 8_000 + 30 + 15 * 2) / 60)] * 4


def test_verdicts():
    assert page.verdict([(0.9, 0.6, 1.0), (0.8, 0.55, 1.0)]) == "agrees"
    assert page.verdict([(0.9, 0.6, 1.0), (0.2, 0.0, 0.45)]) == "disagrees"
    assert page.verdict([(0.9, 0.6, 1.0), (0.5, 0.2, 0.8)]) == "within seed noise"
    assert page.verdict([]) == "-"


def test_collapse_on_normalised_scores():
    e = manifest.entry("fig5-walker-run")
    def value(v, s, step):  # sac seed 1 falls to 5% of sac's best late on; lfiw seed 0 dips only early
        if v == "sac" and s == 1 and step >= 1_500_000:
            return 25.0
        if v == "lfiw" and s == 0 and step == 200_000:
            return 1.0
        return 500.0
    df = _runs(e, {}, value=value).assign(stem=lambda d: d["method"])
    assert page.collapses(df, e, e.steps) == {"sac": 1, "lfiw": 0, "remert": 0, "foda": 0}
    # Brax hopper's reference has random = -20.27: 10% of the best is measured from it, not from 0
    hop = manifest.entry("fig6-hopper")
    # a late 20 is below 10% of the best 300 in raw returns, not on the normalised scale
    # ((20 + 20.27) / 3254.6 = 0.0124 against 0.1 x (300 + 20.27) / 3254.6 = 0.0098); -5 is below on both
    late = lambda v, s, step: ({0: 20.0, 1: -5.0}.get(s, 300.0) if step > 1_000_000 else 300.0) if v == "sac" else 300.0
    df = _runs(hop, {}, value=late).assign(stem=lambda d: d["method"])
    assert page.collapses(df, hop, hop.steps)["sac"] == 1


def test_entry_summary_and_page(tmp_path):
    results = str(tmp_path / "results")
    e = manifest.entry("fig5-walker-run")
    better = lambda v, s, step: (900.0 if v == "foda" else 300.0) + 10 * s
    store.merge(_job(tmp_path, e.name, _runs(e, {}, value=better)), e.name, results)
    s = page.entry_summary(results, e, reps=200)
    assert s["step"] == 2_000_000 and list(s["final"]["foda"]) == [900.0, 910.0, 920.0, 930.0, 940.0]
    assert all(p[0] == 1.0 and p[1] > 0.5 for p in s["pois"].values()) and set(s["pois"]) == {"sac", "lfiw", "remert"}
    row = page.suite_table([s]).splitlines()[2]
    assert row.startswith("| walker-run | 2,000,000 | 5 | 320.0 ± 14.1 (320.0) |") and row.endswith("| agrees |")
    doc = tmp_path / "results.md"
    doc.write_text(f"# R\n\n{page.BEGIN}\nstale text\n{page.END}\n\n# Earlier\nkept\n")
    page.write(str(doc), page.render(results, reps=200, figures_dir=str(tmp_path)))
    text = doc.read_text()
    assert "stale text" not in text and text.endswith("# Earlier\nkept\n") and "| walker-run | 2,000,000 |" in text
    assert os.path.exists(tmp_path / "figure5.png")
    (tmp_path / "plain.md").write_text("no markers\n")
    with pytest.raises(ValueError, match="no '<!-- campaign:begin -->'"):
        page.write(str(tmp_path / "plain.md"), "x")


def test_ablation_rows(tmp_path):
    results = str(tmp_path / "results")
    base, f7 = manifest.entry("fig5-cheetah-run"), manifest.entry("fig7-cheetah-run")
    score = {"sac": 400.0, "lfiw": 500.0, "remert": 500.0, "foda": 800.0, "foda_eta0-5": 800.0,
             "foda_eta0-15": 100.0, "foda-c": 700.0, "foda-v": 400.0}
    stem = lambda v: f"foda_eta0-{v.split('=')[1]}" if "eta0=" in v else v
    for e in (base, f7):
        frame = _runs(e, {}, value=lambda v, s, step: score[v] + s)
        store.merge(_job(tmp_path, e.name, frame), e.name, results)
    text = page.ablation_table(results, reps=200)
    rows = {line.split(" | ")[2]: line for line in text.splitlines()[2:]}
    assert set(rows) == {"foda_eta0-5", "foda_eta0-15", "foda-c", "foda-v"}
    assert "| 0.75 (effect +400.0) |" in rows["foda-c"] and "| 0.00 (effect +400.0) |" in rows["foda-v"]
    assert rows["foda_eta0-15"].endswith("| disagrees |") and rows["foda_eta0-5"].endswith("| agrees |")
    assert stem("foda eta0=5") == "foda_eta0-5"


def test_cli_errors_and_command():
    def run(*args):
        return subprocess.run([sys.executable, "-m", "experiments.campaign", *args], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
    bad = run("command", "fig9-nope")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "unknown entry 'fig9-nope'" in bad.stderr
    ok = run("command", "fig6-humanoid")
    assert ok.returncode == 0 and len(ok.stdout.splitlines()) == 2 and "--method=remert,foda" in ok.stdout
    assert all(line.startswith("foda-compare --suite=mujoco ") for line in ok.stdout.splitlines())


def test_program_runs_the_module_of_its_console_script():
    """``campaign run`` starts ``python -m MODULE`` and records ``SCRIPT ARGS``: pyproject's script
    SCRIPT must run that MODULE's main, and the module must run as a program."""
    import tomllib

    scripts = tomllib.loads(open(os.path.join(ROOT, "pyproject.toml")).read())["project"]["scripts"]
    variants = manifest.entry("fig5-cheetah-run").variants
    module = manifest.program_module(variants)
    script = manifest.program_command(variants, []).strip()
    assert scripts[script] == module + ":main"
    assert 'if __name__ == "__main__":' in open(os.path.join(ROOT, *module.split(".")) + ".py").read()


def test_diverged_runs_are_counted(tmp_path):
    results = str(tmp_path / "results")
    e = manifest.entry("fig5-walker-run")
    frame = _runs(e, {})
    frame["diverged_at"] = np.where((frame["method"] == "foda") & (frame["seed"] == 2), 300_000, np.nan)
    store.merge(_job(tmp_path, e.name, frame), e.name, results)
    s = page.entry_summary(results, e, reps=100)
    assert s["diverged"] == {"foda": 1}
    assert "none; diverged: foda 1 |" in page.suite_table([s])


def test_run_an_entry_end_to_end_then_merge(tmp_path, monkeypatch):
    """``campaign run`` on a tiny builtin entry: the compare process writes as it goes, the job's
    records sit beside it, and ``merge`` + ``status`` read it as a complete entry."""
    from experiments.campaign import run

    tiny = manifest.Entry("test-pendulum", "5", "builtin", "pendulum", manifest._methods("sac", "foda"), 400)
    monkeypatch.setitem(manifest.ENTRIES, tiny.name, tiny)
    monkeypatch.setattr(manifest, "SEEDS", 1)
    monkeypatch.setattr(manifest, "SETTINGS", ("--hidden=8,8", "--batch-size=8", "--buffer-size=1000",
                                               "--fast-size=10", "--warmup=100", "--chunk-steps=100",
                                               "--eval-every=200", "--eval-episodes=1", "--no-progress",
                                               "--no-plots"))
    monkeypatch.setenv("FODA_COMMIT", "abc123")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    out = str(tmp_path / "out")
    assert run.run_entry(tiny.name, out, max_minutes=5) == 0
    root = os.path.join(out, tiny.name)
    assert json.load(open(os.path.join(root, "device.json")))["commit"] == "abc123"
    rec = json.load(open(os.path.join(root, "run.json")))["programs"]
    assert [p["rc"] for p in rec] == [0] and rec[0]["command"].startswith("foda-compare --suite=")
    assert "--method=sac,foda" in rec[0]["command"] and "--num-seeds=1" in rec[0]["command"]
    assert os.path.exists(os.path.join(root, "p0", "pendulum", "metrics.csv"))
    results = str(tmp_path / "results")
    store.merge(root, tiny.name, results)
    done = status.reached(store.load_entry(results, tiny), tiny)
    assert done == {"sac_seed0": 400, "foda_seed0": 400}
