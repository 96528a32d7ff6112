"""Checkpoints of a whole run directory, with orbax (layout: docs/runs.md).

``RUN_DIR/checkpoints/<env_step>/`` holds two orbax items:

* ``state``: the run-stacked TrainState (every network, target and
  optimiser state, the replay buffer, env states, RNG keys, counters and
  Hyper), saved from a host copy;
* ``meta``: JSON with a format name and version, the Config, the Layout
  (given by the caller's ``meta``), the RunSpec
  labels and keys, the run options (:class:`foda_jax.runner.options.RunOptions`), the
  CLI's arguments, the length and CRC32 of ``metrics.csv`` at that moment,
  a CRC32 of every state leaf (orbax does not checksum data; we verify on
  load), and a SHA-256 over all of it (:mod:`foda_jax.runner.rundir.integrity`), so
  nothing a resume trusts can change unnoticed.

Orbax writes each step into ``<step>.orbax-checkpoint-tmp-*`` and renames it
when complete, and deletes checkpoints beyond the newest ``keep`` only after
that rename, so a kill mid-save leaves the previous checkpoints intact; an
unfinished temporary directory is never listed as a step (and is cleaned up
when a writable :class:`Manager` opens the directory on resume). A save
that fails for want of disk space or a file-size limit removes its
temporary directory and raises a one-line
:class:`foda_jax.runner.rundir.failures.MachineError`.

:func:`load` only reads: a failed load leaves the run directory untouched.
Every reader (resume, :func:`read_actor`, :func:`peek`) refuses a checkpoint
that is not the run's own (:func:`read_meta`): one whose metadata holds
another env step than its folder's name, or another env, Config field no
resume may change, or runs than the run directory records of itself
(``run_info.json``, or a comparison task's ``task.json``;
:mod:`foda_jax.runner.rundir.ownership`). How the state's leaves are stored and
checksummed: :mod:`foda_jax.runner.rundir.leaves`.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import time
import zlib
from typing import Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from foda_jax import layout as layouts
from foda_jax import train
from foda_jax.agent import Agent, build
from foda_jax.config import Config, ConfigError, Hyper
from foda_jax.runner.rundir import failures, integrity, leaves, ownership, policy_export
from foda_jax.runner.rundir.leaves import keys_from_list, keys_to_list, leaf_checksums
from foda_jax.runner.memory import check_memory as check_replay_memory
from foda_jax.runner.options import MOVED_FROM_CONFIG
from foda_jax.runner.rundir.runinfo import config_dict
from foda_jax.runner.spec import RunSpec

FORMAT = "foda_jax.checkpoint"
FORMAT_VERSION = 2  # 2: the metadata is sealed by a SHA-256 (runner.rundir.integrity)
SUBDIR = "checkpoints"
DISCARDED = "discarded"  # where --resume-step moves the checkpoints after the chosen one
METRICS = "metrics.csv"
# Config fields this foda_jax no longer has, with the values that ran as it does now: a checkpoint
# that holds one of them loads; any other value is refused as an unknown field. merge_rows: either
# (merged forwards computed the same gradients, to float rounding); critics_apart: False (the
# member-axis ensemble, the one critic layout now; two networks have another parameter tree).
REMOVED_FIELDS = {"update_unroll": (1,), "sample_ahead": (False,), "merge_rows": (None, False, True),
                  "critics_apart": (None, False)}


def removed_as_now(name: str, value) -> bool:
    """Whether ``name`` is one of :data:`REMOVED_FIELDS` held at a value that ran as it does now."""
    return name in REMOVED_FIELDS and value in REMOVED_FIELDS[name]


class CheckpointError(ConfigError):
    """A missing, foreign, corrupt or incompatible checkpoint; one line, CLI exit 2."""


def checkpoint_dir(run_dir: str) -> str:
    """``RUN_DIR/checkpoints``."""
    return os.path.join(os.path.abspath(run_dir), SUBDIR)


@contextlib.contextmanager
def _quiet(level_shown: int = logging.ERROR):
    """Hide orbax's absl chatter below ``level_shown`` (default: errors still show) for one call."""
    log = logging.getLogger("absl")
    level = log.level
    log.setLevel(level_shown)
    try:
        yield
    finally:
        log.setLevel(level)


def _orbax(directory: str, keep: Optional[int] = None, read_only: bool = False) -> ocp.CheckpointManager:
    """A synchronous orbax manager over ``directory`` (read-only: creates and deletes nothing)."""
    with _quiet():
        opts = ocp.CheckpointManagerOptions(
            read_only=read_only, create=not read_only, cleanup_tmp_directories=not read_only,
            enable_async_checkpointing=False,
            preservation_policy=None if keep is None else ocp.checkpoint_managers.LatestN(keep),
            atomicity_options=ocp.options.AtomicityOptions(mode=ocp.options.AtomicityMode.ATOMIC_RENAME))
        return ocp.CheckpointManager(directory, options=opts)


# --- (de)serialising the pieces of a RunSpec ---------------------------------
def config_from_dict(d: dict) -> Config:
    """Inverse of :func:`foda_jax.runinfo.config_dict`; unknown fields are refused. The Layout
    fields and run options an older foda_jax saved among the Config's are left out
    (:func:`foda_jax.layout.from_meta` and :func:`foda_jax.runner.options.saved_options` read them)."""
    d = {k: v for k, v in d.items() if k not in layouts.FIELDS and k not in MOVED_FROM_CONFIG}
    known = {f.name for f in dataclasses.fields(Config)}
    extra = sorted(k for k in set(d) - known if not removed_as_now(k, d[k]))
    gone = [k for k in extra if k in REMOVED_FIELDS]
    if gone:
        raise CheckpointError(f"checkpoint config holds {gone[0]}={d[gone[0]]!r}, a setting this foda_jax "
                              f"no longer has (it runs as {gone[0]}={REMOVED_FIELDS[gone[0]][-1]!r}); "
                              f"start a fresh run")
    if extra:
        raise CheckpointError(f"checkpoint config has fields this foda_jax does not know: {', '.join(extra)}")
    d = {k: v for k, v in d.items() if not removed_as_now(k, v)}
    if "hidden" in d:
        d["hidden"] = tuple(d["hidden"])
    if d.get("learners") is not None:
        d["learners"] = frozenset(d["learners"])
    return Config(**d)


def metrics_length(run_dir: str) -> Dict[str, int]:
    """Bytes, data rows and CRC32 of ``RUN_DIR/metrics.csv`` (those of an empty file if absent)."""
    path = os.path.join(run_dir, METRICS)
    if not os.path.exists(path):
        return {"bytes": 0, "rows": 0, "crc32": zlib.crc32(b"")}
    with open(path, "rb") as f:
        data = f.read()
    return {"bytes": len(data), "rows": max(0, data.count(b"\n") - 1), "crc32": zlib.crc32(data)}


# --- writing ---------------------------------------------------------------
class Manager:
    """Saves a run's TrainState and metadata under ``RUN_DIR/checkpoints``.

    ``every`` env steps (0: only when forced, i.e. at the end) at chunk
    boundaries, keeping the newest ``keep``. ``meta`` is extra JSON stored in
    every checkpoint (the CLI puts its options and arguments there).
    """

    def __init__(self, run_dir: str, run_spec: RunSpec, every: int, keep: int = 3, meta: Optional[dict] = None):
        if every < 0 or keep < 1:
            raise ConfigError(f"checkpoint interval must be >= 0 and keep >= 1, got {every}, {keep}")
        self.run_dir, self.run_spec, self.every, self.keep = run_dir, run_spec, int(every), int(keep)
        self.extra = dict(meta or {})
        self.dir = checkpoint_dir(run_dir)
        self._mgr = _orbax(self.dir, keep=self.keep)
        self._last = self.latest_step() or 0
        self.saved_at: Optional[float] = None  # time.time() of this process's newest save

    def all_steps(self) -> List[int]:
        """Env steps of the finished checkpoints, ascending."""
        return sorted(self._mgr.all_steps())

    def latest_step(self) -> Optional[int]:
        """Env step of the newest finished checkpoint, or None."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def maybe_save(self, env_steps: int, state, force: bool = False) -> bool:
        """Save if a multiple of ``every`` was passed since the last save, or ``force``."""
        due = self.every > 0 and env_steps // self.every > self._last // self.every
        if not (due or force) or env_steps in self.all_steps():
            return False
        self.save(env_steps, state)
        return True

    def save(self, env_steps: int, state) -> None:
        """Write the checkpoint of ``state`` at ``env_steps`` now (blocking, atomic)."""
        host = jax.device_get(state)
        meta = {"format": FORMAT, "version": FORMAT_VERSION, "env_steps": int(env_steps),
                "iterations": int(np.asarray(host.step).reshape(-1)[0]),
                "config": config_dict(self.run_spec.cfg), "labels": self.run_spec.labels,
                "keys": keys_to_list(self.run_spec.keys), "metrics": metrics_length(self.run_dir),
                "checksums": leaf_checksums(host), "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                **self.extra}
        meta = integrity.seal(meta)
        args = ocp.args.Composite(state=ocp.args.StandardSave(leaves.storable(host)), meta=ocp.args.JsonSave(meta))
        try:  # a failure is reported once, below, not as orbax's log records and threads' tracebacks
            with _quiet(logging.CRITICAL), failures.background_errors_hidden():
                self._mgr.save(int(env_steps), args=args, force=True)
                self._mgr.wait_until_finished()
        except Exception as e:
            failures.remove_unfinished_saves(self.dir)
            machine = failures.classify(e, f"saving checkpoint {env_steps} in {self.dir}", self.dir)
            if machine is None:
                raise
            raise machine from None
        self._last, self.saved_at = int(env_steps), time.time()

    def age_s(self) -> Optional[float]:
        """Seconds since the newest finished checkpoint was written (None if there is none)."""
        if self.saved_at is not None:
            return time.time() - self.saved_at
        step = self.latest_step()
        if step is None:
            return None
        try:
            return time.time() - os.path.getmtime(os.path.join(self.dir, str(step)))
        except OSError:
            return None

    def close(self) -> None:
        """Release orbax's resources."""
        with _quiet():
            self._mgr.close()


# --- reading -----------------------------------------------------------------
@dataclasses.dataclass
class Restored:
    """A loaded checkpoint: the RunSpec to continue, the state, its metadata, the built agent."""

    run_spec: RunSpec
    state: object  # run-stacked TrainState on the default device
    meta: dict
    step: int  # env steps done
    agent: Agent  # built from the saved Config and Layout (its env built once)


def open_run(run_dir: str) -> ocp.CheckpointManager:
    """A read-only orbax manager of a run directory's checkpoints; refuses non-run dirs."""
    if not os.path.isdir(run_dir):
        what = "is not a directory" if os.path.exists(run_dir) else "does not exist"
        raise CheckpointError(f"run directory {run_dir} {what}")
    d = checkpoint_dir(run_dir)
    if not os.path.isdir(d):
        raise CheckpointError(f"{run_dir} is not a foda_jax run directory (no {SUBDIR}/ inside)")
    mgr = _orbax(d, read_only=True)
    if not mgr.all_steps():
        raise CheckpointError(f"{run_dir} has no finished checkpoint in {SUBDIR}/")
    return mgr


def read_meta(mgr: ocp.CheckpointManager, step: int) -> dict:
    """The validated JSON metadata of checkpoint ``step``."""
    where = f"checkpoint {step} in {mgr.directory}"
    try:
        with _quiet():
            meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    except Exception as e:  # orbax raises many types; any of them means unreadable
        raise CheckpointError(f"{where} has no readable foda_jax metadata "
                              f"(foreign or corrupt: {_first_line(e)})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{where} is not a foda_jax checkpoint (foreign format)")
    if meta.get("version") != FORMAT_VERSION:
        raise CheckpointError(f"{where} has format version {meta.get('version')}; "
                              f"this foda_jax reads version {FORMAT_VERSION}")
    problem = integrity.verify(meta)
    if problem:
        raise CheckpointError(f"{where} has metadata that {problem}")
    for k in ("env_steps", "config", "labels", "keys", "metrics", "checksums"):
        if k not in meta:
            raise CheckpointError(f"{where} metadata lacks {k!r} (corrupt)")
    if meta["env_steps"] != step:
        raise CheckpointError(f"{where} holds env step {meta['env_steps']}, not {step}: it was moved or "
                              f"copied there from another step, so it is not this run's checkpoint {step}")
    problem = ownership.foreign_to_run(os.path.dirname(os.path.abspath(str(mgr.directory))), meta)
    if problem:
        raise CheckpointError(f"{where} is not this run's: {problem}")
    return meta


def abstract_state(cfg: Config, keys: jax.Array, agent: Optional[Agent] = None):
    """ShapeDtypeStructs of the run-stacked TrainState of ``cfg`` (nothing allocated)."""
    agent = agent if agent is not None else build(cfg)
    hypers = jax.tree_util.tree_map(lambda _: jax.ShapeDtypeStruct((keys.shape[0],), jnp.float32), Hyper())
    return jax.eval_shape(jax.vmap(lambda k, h: train.init_state(agent, k, h)), keys, hypers)


def read_state(mgr: ocp.CheckpointManager, step: int, meta: dict, abstract):
    """The host (numpy) state of checkpoint ``step``, checked against ``meta``'s checksums."""
    where = f"checkpoint {step} in {mgr.directory}"
    target = leaves.storable(jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), abstract))  # lazily zeroed
    failures.hide_closed_loop_callbacks()  # a failed read's late callbacks would print tracebacks
    try:
        with _quiet():
            host = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target))).state
    except Exception as e:
        raise CheckpointError(f"{where} is corrupt or does not match its config ({_first_line(e)})") from None
    host = leaves.restored(host, abstract)
    sums = leaf_checksums(host)
    bad = [k for k in meta["checksums"] if sums.get(k) != meta["checksums"][k]]
    if bad or set(sums) != set(meta["checksums"]):
        what = bad[0] if bad else "its tree structure"
        raise CheckpointError(f"{where} is corrupt: {what} fails its checksum")
    if int(np.asarray(host.step).reshape(-1)[0]) * meta["config"].get("num_envs", 1) != meta["env_steps"]:
        raise CheckpointError(f"{where} is corrupt: its state's step does not match env step {meta['env_steps']}")
    return host


def read_actor(run_dir: str, step: Optional[int] = None):
    """(metadata, env step, run-stacked actor params [R, ...]) of checkpoint ``step`` (default: newest).

    Only the actor's arrays are read (an orbax partial restore: never the
    replay buffer), each checked against the checkpoint's CRC32. Raises
    CheckpointError (one line) for a missing, foreign or corrupt checkpoint.
    """
    mgr = open_run(run_dir)
    have = sorted(mgr.all_steps())
    if step is not None and int(step) not in have:
        raise CheckpointError(f"{run_dir} has no checkpoint at env step {step}; it has {', '.join(map(str, have))}")
    step = have[-1] if step is None else int(step)
    meta = read_meta(mgr, step)
    where = f"checkpoint {step} in {mgr.directory}"
    path = os.path.join(checkpoint_dir(run_dir), str(step), "state")
    ckptr = ocp.PyTreeCheckpointer()
    failures.hide_closed_loop_callbacks()
    try:
        with _quiet():
            tree = ckptr.metadata(path).item_metadata.tree
            like = {"actor": {"params": jax.tree_util.tree_map(
                lambda m: np.zeros(m.shape, m.dtype), tree["actor"]["params"])}}
            args = ocp.args.PyTreeRestore(item=like, partial_restore=True, restore_args=jax.tree_util.tree_map(
                lambda _: ocp.RestoreArgs(restore_type=np.ndarray), like))
            params = ckptr.restore(path, args=args)["actor"]["params"]
    except Exception as e:  # orbax raises many types; any of them means unreadable
        raise CheckpointError(f"{where}: the actor cannot be read ({_first_line(e)})") from None
    sums, want = leaf_checksums(params), meta["checksums"]
    bad = [k for k in sums if want.get(".actor.params" + k) != sums[k]]
    if bad:
        raise CheckpointError(f"{where} is corrupt: .actor.params{bad[0]} fails its checksum")
    return meta, step, params


def load(run_dir: str, step: Optional[int] = None, check_memory: bool = True) -> Restored:
    """Read and verify checkpoint ``step`` (default: newest) of ``run_dir``; modifies nothing.

    Raises CheckpointError (one line) for a non-run directory, a foreign or
    corrupt checkpoint; when the chosen one is corrupt, the message names the
    earlier checkpoints that ``--resume-step`` can fall back to.
    """
    with _chosen(run_dir, step) as (mgr, step):
        meta = read_meta(mgr, step)
        cfg, keys = _spec_parts(meta, f"checkpoint {step} in {mgr.directory}")
        agent = build(cfg, layout=layouts.from_meta(meta))  # the saved layout: its optimiser states' tree
        if check_memory:
            check_replay_memory(cfg, keys.shape[0], agent.spec)
        host = read_state(mgr, step, meta, abstract_state(cfg, keys, agent))
    state = jax.device_put(host)
    return Restored(RunSpec(cfg, list(meta["labels"]), state.hyper, keys), state, meta, step, agent)


def peek(run_dir: str, step: Optional[int] = None) -> dict:
    """The validated metadata of checkpoint ``step`` (default: newest), without reading the state."""
    with _chosen(run_dir, step) as (mgr, step):
        meta = read_meta(mgr, step)
        _spec_parts(meta, f"checkpoint {step} in {mgr.directory}")
    return meta


@contextlib.contextmanager
def _chosen(run_dir: str, step: Optional[int]):
    """(read-only manager, step) of ``run_dir``; a CheckpointError inside gets the fallback hint."""
    mgr = open_run(run_dir)
    try:
        steps = sorted(mgr.all_steps())
        if step is not None and step not in steps:
            raise CheckpointError(f"{run_dir} has no checkpoint at env step {step}; "
                                  f"it has {', '.join(map(str, steps))}")
        step = steps[-1] if step is None else step
        try:
            yield mgr, step
        except CheckpointError as e:
            earlier = [s for s in steps if s < step]
            if not earlier:
                raise
            raise CheckpointError(f"{e}; earlier checkpoints: {', '.join(map(str, reversed(earlier)))} "
                                  f"(continue from one with --resume-step {earlier[-1]})") from None
    finally:
        mgr.close()


def _spec_parts(meta: dict, where: str):
    """(Config, keys) from checkpoint metadata; CheckpointError if they are malformed."""
    try:
        cfg = config_from_dict(meta["config"]).validate()
        keys = keys_from_list(meta["keys"])
    except CheckpointError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise CheckpointError(f"{where} has corrupt metadata ({_first_line(e)})") from None
    if keys.ndim != 2 or keys.shape[0] != len(meta["labels"]):
        raise CheckpointError(f"{where} has corrupt metadata (keys do not match the runs)")
    return cfg, keys


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0][:200]}" if text else type(e).__name__


# --- preparing a run directory for a resume ----------------------------------
def check_metrics(run_dir: str, meta: dict) -> None:
    """Refuse a resume whose metrics.csv is shorter than when the checkpoint was taken, or whose
    first bytes (the rows the checkpoint vouches for) changed since."""
    want = int(meta["metrics"]["bytes"])
    path = os.path.join(run_dir, METRICS)
    have = metrics_length(run_dir)["bytes"]
    if have < want:
        raise CheckpointError(f"{path} has {have} bytes, fewer than the "
                              f"{want} it had at checkpoint {meta['env_steps']}; it was modified")
    if integrity.prefix_crc(path, want) != meta["metrics"]["crc32"]:
        raise CheckpointError(f"{path} differs from what checkpoint {meta['env_steps']} recorded (its first "
                              f"{want} bytes changed); it was modified")


def truncate_metrics(run_dir: str, meta: dict) -> int:
    """Cut metrics.csv back to its length at the checkpoint; returns the rows dropped."""
    check_metrics(run_dir, meta)
    path = os.path.join(run_dir, METRICS)
    before = metrics_length(run_dir)["rows"]
    if os.path.exists(path):
        os.truncate(path, int(meta["metrics"]["bytes"]))
    return before - metrics_length(run_dir)["rows"]


def discard_after(run_dir: str, step: int) -> List[int]:
    """Move checkpoints newer than ``step`` to ``RUN_DIR/discarded/<stamp>/``, and policy
    exports newer than it to ``RUN_DIR/discarded/<stamp>/policies/`` (never deletes);
    returns the checkpoint steps moved."""
    d = checkpoint_dir(run_dir)
    newer = sorted(int(n) for n in os.listdir(d) if n.isdigit() and int(n) > step)
    dest = os.path.join(os.path.abspath(run_dir), DISCARDED, time.strftime("%Y%m%d-%H%M%S"))
    for s in newer:
        os.makedirs(dest, exist_ok=True)
        shutil.move(os.path.join(d, str(s)), os.path.join(dest, str(s)))
    policy_export.discard_after(run_dir, step, dest)
    return newer
