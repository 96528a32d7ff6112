"""One naming scheme (foda_jax.runner.report.names) and each run's own record (foda_jax.runner.report.records)."""
from __future__ import annotations

import json
import os

import pytest

import foda_jax
from foda_jax.runner.rundir import taskdir
from foda_jax.config import Config
from foda_jax.runner import spec
from foda_jax.runner.report import names, records, tensorboard, tracking
from foda_jax.runner.rundir import runinfo


def lab(method, seed=0, eta0=10.0, temp=5.0, **extra):
    """A run label as :func:`foda_jax.runner.spec.labels` writes it."""
    return {"method": method, "seed": seed, "eta0": eta0, "lfiw_temp": temp, **extra}


NAMED = [
    # one eta0: no hyperparameter in any name
    ([lab("sac"), lab("foda"), lab("foda", 1)], ["sac_seed0", "foda_seed0", "foda_seed1"]),
    # an eta0 sweep of foda (sac keeps the first value in its label, unnamed)
    ([lab("sac", eta0=5.0), lab("foda", eta0=5.0), lab("foda", eta0=7.5)],
     ["sac_seed0", "foda_eta0-5_seed0", "foda_eta0-7.5_seed0"]),
    # the ablations in a sweep take the default eta0, so theirs is not swept
    ([lab("foda", eta0=5.0), lab("foda", eta0=15.0), lab("foda-c"), lab("foda-v"), lab("foda-lr")],
     ["foda_eta0-5_seed0", "foda_eta0-15_seed0", "foda-c_seed0", "foda-v_seed0", "foda-lr_seed0"]),
    # an ablation's own eta0 sweep is named like foda's
    ([lab("foda-c", eta0=5.0), lab("foda-c", eta0=10.0)], ["foda-c_eta0-5_seed0", "foda-c_eta0-10_seed0"]),
    # a temperature sweep: every method that uses omega names it, sac does not
    ([lab("lfiw", temp=2.5), lab("lfiw", temp=5.0), lab("foda-lr", 3, temp=2.5), lab("foda-lr", 3),
      lab("sac", temp=2.5), lab("sac")],
     ["lfiw_temp-2.5_seed0", "lfiw_temp-5_seed0", "foda-lr_temp-2.5_seed3", "foda-lr_temp-5_seed3",
      "sac_seed0_run4", "sac_seed0_run5"]),
    # one non-default temperature is not a sweep
    ([lab("lfiw", temp=2.5), lab("remert", temp=2.5)], ["lfiw_seed0", "remert_seed0"]),
    # both swept
    ([lab("foda", eta0=5.0, temp=2.5), lab("foda", eta0=10.0, temp=5.0)],
     ["foda_eta0-5_temp-2.5_seed0", "foda_eta0-10_temp-5_seed0"]),
]


@pytest.mark.parametrize("labels, expected", NAMED)
def test_run_names(labels, expected):
    assert names.run_names(labels) == expected


@pytest.mark.parametrize("labels, expected", NAMED)
def test_names_parse_back_to_their_run(labels, expected):
    for r, name in enumerate(expected):
        assert names.select_run(labels, name) == r
        got = names.parse_name(name)
        assert got.get("method") == labels[r]["method"] and got.get("seed") == labels[r]["seed"]
        for key in ("eta0", "lfiw_temp"):
            if key in got:
                assert got[key] == labels[r][key]


def test_comparison_stems_are_the_run_names():
    """A comparison's variant-labelled runs: its CSV stems (kept as they were) are the names
    TensorBoard, the policies and the console use, eta0 named only in a sweep."""
    sweep = spec.labels(["foda", "foda-c", "sac"], [5.0, 15.0], [5.0], [0, 1], variants=True, sweep_eta0=True)
    stems = [taskdir.run_stem(x) for x in sweep]
    assert stems == ["foda_eta0-5_seed0", "foda_eta0-5_seed1", "foda_eta0-15_seed0", "foda_eta0-15_seed1",
                     "foda-c_seed0", "foda-c_seed1", "sac_seed0", "sac_seed1"]
    assert names.run_names(sweep) == stems
    one = spec.labels(["sac", "foda"], [10.0], [5.0], [0], variants=True)
    assert [taskdir.run_stem(x) for x in one] == names.run_names(one) == ["sac_seed0", "foda_seed0"]
    # foda-sensitivity labels one eta0 as a sweep: the variant decides
    single = spec.labels(["foda"], [5.0], [5.0], [0], variants=True, sweep_eta0=True)
    assert [taskdir.run_stem(x) for x in single] == names.run_names(single) == ["foda_eta0-5_seed0"]
    assert names.group_name(single[0], single) == "foda_eta0-5"


def test_older_names_still_select():
    """Run directories written under the earlier scheme name runs ``foda-eta0_10-seed1``."""
    labels = [lab("sac"), lab("foda"), lab("foda-c", eta0=10.0), lab("foda", 1, temp=2.5)]
    assert names.parse_name("foda-c-eta0_10-seed0") == {"method": "foda-c", "eta0": 10.0, "seed": 0}
    assert names.parse_name("sac-seed0-run1") == {"method": "sac", "seed": 0, "_index": 1}
    assert [names.select_run(labels, n) for n in ("sac-seed0", "foda-eta0_10-seed0", "foda-c-seed0",
                                                  "foda-temp_2.5-seed1")] == [0, 1, 2, 3]
    with pytest.raises(names.RunChoiceError, match="cannot read 'fast'"):
        names.parse_name("fast_seed0")
    with pytest.raises(names.RunChoiceError, match="cannot read 'eta0-x'"):
        names.parse_name("foda_eta0-x")


CFG = Config(method="sac", learners=frozenset({"disc", "value", "remert"}), hidden=(16, 16))


def test_each_run_records_its_own_method_hyper_and_learners():
    labels = [lab("sac"), lab("foda", eta0=7.5), lab("remert", 1), lab("foda-v"), lab("lfiw", temp=2.5)]
    recs = records.run_records(CFG, labels)
    assert [r["name"] for r in recs] == names.run_names(labels)
    sac, foda, remert, foda_v, lfiw = recs
    assert sac["method"] == "sac" and sac["learners"] == [] and "eta0" not in sac and "lfiw_temp" not in sac
    assert (foda["method"], foda["eta0"], foda["lfiw_temp"], foda["learners"]) == ("foda", 7.5, 5.0,
                                                                                   ["disc", "value"])
    assert "eta0" not in remert and remert["lfiw_temp"] == 5.0 and remert["learners"] == ["disc", "remert"]
    assert (remert["remert_k"], remert["remert_b"], remert["remert_lo"], remert["remert_hi"]) == (3.0, -0.3, 0.6, 1.5)
    assert foda_v["eta0"] == 10.0 and foda_v["method"] == "foda-v"
    assert lfiw["lfiw_temp"] == 2.5 and "eta0" not in lfiw
    for r in recs:  # the shared fields are the program's
        assert r["env"] == "pendulum" and r["hidden"] == [16, 16] and r["seed"] == labels[recs.index(r)]["seed"]
        assert "remert_k" not in r or r["method"] == "remert"
    per = records.run_record(Config(method="per"), [lab("per")], 0)
    assert (per["per_alpha"], per["per_beta"], per["learners"]) == (0.6, 0.4, ["per"]) and "lfiw_temp" not in per
    # a Config or its dict give the same record; a variant label is kept
    assert records.run_records(runinfo.config_dict(CFG), labels) == recs
    assert records.run_record(CFG, [lab("sac", variant="sac")], 0)["variant"] == "sac"


def test_run_config_is_the_runs_own():
    assert records.run_config(CFG, lab("foda")) == Config(method="foda", learners=frozenset({"disc", "value"}),
                                                          hidden=(16, 16))
    assert records.run_config(CFG, lab("sac")).active_learners == frozenset()


def test_tensorboard_hparams_and_wandb_config_are_the_records():
    labels = [lab("sac"), lab("foda")]
    recs = records.run_records(CFG, labels)
    hp = tensorboard.hparams_of(recs[0])
    assert hp["method"] == "sac" and hp["learners"] == "[]" and "eta0" not in hp and hp["hidden"] == "[16, 16]"
    assert tensorboard.hparams_of(recs[1])["eta0"] == 10.0
    wb = tracking.wandb_configs(labels, runinfo.config_dict(CFG))
    assert wb == {"sac_seed0": recs[0], "foda_seed0": recs[1]} and wb["sac_seed0"]["hidden"] == [16, 16]
    assert tracking.group_of(labels[1], labels, "pendulum") == "pendulum/foda"


def test_version_and_provenance(tmp_path):
    import importlib.metadata

    from foda_jax import _version

    assert foda_jax.__version__ == importlib.metadata.version("foda_jax")

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    assert _version.pyproject_version(os.path.join(root, "pyproject.toml")) == foda_jax.__version__
    assert _version.pyproject_version(str(tmp_path / "none.toml")) is None
    first = runinfo.record_provenance(str(tmp_path), argv=["compare", "--x"])
    assert first["argv"] == ["compare", "--x"] and first["foda_jax"] == foda_jax.__version__
    assert first["devices"] and "jax" in first["packages"] and first["later_calls"] == []
    assert first["git_commit"] == runinfo.git_commit() and first["git_dirty"] in (True, False, None)
    runinfo.record_provenance(str(tmp_path), argv=["compare", "--resume"])
    info = json.loads((tmp_path / runinfo.FILENAME).read_text())
    assert info["argv"] == ["compare", "--x"] and [c["argv"] for c in info["later_calls"]] == [["compare", "--resume"]]
    (tmp_path / runinfo.FILENAME).write_text("{half")
    runinfo.record_provenance(str(tmp_path))
    assert json.loads((tmp_path / runinfo.FILENAME).read_text())["later_calls"] == []
    assert [p for p in os.listdir(tmp_path) if p.startswith("run_info.json.damaged-")]


def test_git_dirty_outside_a_repository(tmp_path):
    assert runinfo.git_dirty(str(tmp_path)) is None
