"""foda_jax.runner.options: the host-side RunOptions out of the run's identity (Config).

* a saved Config dict of an older foda_jax (with chunk_steps, eval_episodes and the NaN
  test hook among its fields) still loads, and those fields become the run's saved options;
* the flags a resume (or a restart) may give follow the fields' metadata;
* a resume takes a saved option from the flag, else the checkpoint, and a process option
  (the NaN hook, devices, ...) from this process's flags only;
"""
from __future__ import annotations

import dataclasses

import pytest

from foda_jax import cli, flags
from foda_jax.config import Config, ConfigError, config_dict
from foda_jax.runner.rundir import checkpoint, ownership
from foda_jax.runner import options as run_options
from foda_jax.runner.options import RunOptions

OLD = {"chunk_steps": 500, "eval_episodes": 7, "debug_nan_at_step": 300, "debug_nan_runs": [1]}


def _old_meta(**options) -> dict:
    """Checkpoint metadata as an older foda_jax wrote it: the moved fields in its config."""
    return {"config": {**config_dict(Config(total_steps=4000)), **OLD}, "env_steps": 1000,
            "labels": [{"method": "sac", "seed": 0}], "options": options}


def test_config_is_the_run_identity_only():
    names = {f.name for f in dataclasses.fields(Config)}
    assert len(names) == 21 and not names & set(run_options.FIELDS)
    assert set(run_options.MOVED_FROM_CONFIG) <= set(run_options.FIELDS)


def test_an_old_config_dict_loads_and_its_moved_fields_become_saved_options():
    meta = _old_meta(eval_every=1000, keep=2)
    assert checkpoint.config_from_dict(meta["config"]) == Config(total_steps=4000)
    saved = run_options.saved_options(meta)
    assert saved == {"chunk_steps": 500, "eval_every": 1000, "eval_episodes": 7, "keep": 2}  # not the hook
    newer = {**meta, "options": {**meta["options"], "chunk_steps": 250}}  # recorded options win
    assert run_options.saved_options(newer)["chunk_steps"] == 250
    # the old record and the new checkpoint agree on what the run is
    new_meta = {"config": config_dict(Config(total_steps=4000)), "labels": meta["labels"]}
    assert ownership.mismatch(new_meta, meta["config"], meta["labels"], "run_info.json") is None


def test_resume_flags_follow_the_fields_metadata():
    parser_dests = {a.dest for a in cli.parser()._actions}
    assert set(run_options.FLAGS.values()) <= parser_dests
    assert set(run_options.FLAGS.values()) <= set(flags.RESUME_OPTIONS)
    assert {run_options.FLAGS[f] for f in run_options.PROCESS} <= set(flags.PROCESS_FLAGS)
    assert not {run_options.FLAGS[f] for f in run_options.SAVED} & set(flags.PROCESS_FLAGS)
    assert flags.RESUMABLE_FLAGS == {"steps": "total_steps"}
    assert run_options.from_flags({"no_progress": True, "host_workers": 2, "debug_nan_runs": [1]}) == \
        {"progress": False, "workers": 2, "debug_nan_runs": (1,)}


def test_a_resume_takes_saved_options_but_not_the_processes():
    meta, saved = _old_meta(eval_every=1000), Config(total_steps=4000)
    args = cli.parser().parse_args(["--resume", "x", "--no-progress"])
    out = cli.resumed_options(meta, cli.given_flags(["--resume", "x", "--no-progress"]), args, saved)
    assert (out.chunk_steps, out.eval_every, out.eval_episodes, out.checkpoint_every) == (500, 1000, 7, 2500)
    assert (out.debug_nan_at_step, out.debug_nan_runs, out.progress) == (-1, (), False)  # the hook: off
    argv = ["--resume", "x", "--chunk-steps", "250", "--debug-nan-at-step", "2000"]
    out = cli.resumed_options(meta, cli.given_flags(argv), cli.parser().parse_args(argv), saved)
    assert (out.chunk_steps, out.eval_every, out.debug_nan_at_step) == (250, 1000, 2000)
    with pytest.raises(ConfigError, match="chunk_steps must be positive"):
        RunOptions(chunk_steps=0).validate()


def test_fresh_options_default_from_the_run():
    args = cli.parser().parse_args(["--steps", "40000"])
    cfg = cli.config_from_args(args)
    assert flags.options_from_args(args, cfg) == RunOptions(eval_every=2000)  # 1000-step chunks, 5 episodes
    args = cli.parser().parse_args(["--steps", "40000", "--chunk-steps", "4000", "--eval-episodes", "3"])
    assert flags.options_from_args(args, cfg) == RunOptions(chunk_steps=4000, eval_every=4000, eval_episodes=3,
                                                            checkpoint_every=20000)
