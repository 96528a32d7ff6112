"""Trained policies: :func:`load_policy` turns a run directory into a jitted ``obs -> action``.

::

    from foda_jax import load_policy
    pi = load_policy("runs/pendulum-foda", run="foda_seed1")   # newest checkpoint
    action = pi(obs)                    # obs [obs_dim] or [B, obs_dim] -> [act_dim] / [B, act_dim]
    pi = load_policy(run_dir, run=0, deterministic=False)
    action = pi(obs, key)               # a sample of the tanh-Gaussian policy

Any run of a multi-run program is chosen by index, by (partial) name or by a
dict of label values (:func:`foda_jax.runner.report.names.select_run`). The actor comes
from a checkpoint (only the actor's arrays are read, checked against the
checkpoint's checksums, and the checkpoint against the run's own record and its
folder's env step, :func:`foda_jax.runner.rundir.checkpoint.read_meta`; never the replay buffer) or from a policy-only
export (:mod:`foda_jax.runner.rundir.policy_export`). ``Policy.cfg`` is the run's own
Config (its method and the learners that method uses, not the program's first
method and union) and ``Policy.record`` its record
(:func:`foda_jax.runner.report.records.run_record`: seed, the Hyper fields its method reads).
A multi-host run's directory (its ``hostI-of-H/`` folders, :mod:`foda_jax.hostdirs`)
reads as one program: runs are chosen, indexed and named among every host's runs.
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Callable, List, Optional, Union

import jax
import jax.numpy as jnp

from foda_jax import hostdirs, networks
from foda_jax.runner.report import names, records
from foda_jax.runner.rundir import checkpoint, policy_export
from foda_jax.config import Config, ConfigError

SOURCES = ("auto", "checkpoint", "export")
Step = Union[int, str, None]  # an env step, "best" (exports only) or None (the newest)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A trained actor as a callable: ``policy(obs)`` (mean action) or ``policy(obs, key)`` (a sample).

    ``obs`` [obs_dim] or [B, obs_dim] float -> actions [act_dim] / [B, act_dim] in [-1, 1].
    ``apply(params, obs[, key])`` is the same jitted function with the
    parameters as an argument (for a caller's own jit or scan).
    """

    cfg: Config  # the run's own: its method and learners
    label: dict
    name: str
    run: int  # index of the run in its program (a multi-host run's: among every host's runs)
    env_step: int  # env steps of training behind these parameters
    source: str  # "checkpoint" or "export"
    params: dict  # the actor's parameters of this run (unstacked)
    deterministic: bool
    apply: Callable
    obs_dim: int
    act_dim: int
    eval_return: Optional[float] = None  # the export's eval return, if known
    record: Optional[dict] = None  # the run's record (foda_jax.runner.report.records.run_record)

    def __call__(self, obs, key=None):
        """Actions for ``obs`` ([obs_dim] or [B, obs_dim]); ``key`` only for a sampling policy."""
        obs = jnp.asarray(obs, jnp.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.obs_dim:
            raise ValueError(f"obs must be [{self.obs_dim}] or [B, {self.obs_dim}], got shape {obs.shape}")
        if self.deterministic:
            if key is not None:
                raise ValueError("a deterministic policy takes no key (load it with deterministic=False)")
            return self.apply(self.params, obs)
        if key is None:
            raise ValueError("a sampling policy needs a PRNG key: policy(obs, key)")
        return self.apply(self.params, obs, key)

    def __repr__(self) -> str:
        """One line: env, method, run name, env step, source and shapes (never the parameters)."""
        mode = "mean action" if self.deterministic else "sampling"
        ret = "" if self.eval_return is None else f", eval return {self.eval_return:.4g}"
        return (f"Policy({self.cfg.env}, {self.cfg.method}, run {self.name!r}, env step {self.env_step}, "
                f"from {self.source}{ret}; obs [{self.obs_dim}] -> action [{self.act_dim}], {mode})")


def actor_config(cfg: Config) -> Config:
    """The Config fields the actor's forward reads (sizes, matmul dtype) alone, the rest defaults:
    the runs of a program, whatever their methods, then share one :func:`make_apply`."""
    return Config(hidden=cfg.hidden, matmul_dtype=cfg.matmul_dtype)


@functools.lru_cache(maxsize=32)
def make_apply(cfg: Config, act_dim: int, deterministic: bool = True) -> Callable:
    """Jitted ``apply(params, obs) -> tanh(mu)`` or ``apply(params, obs, key) -> a ~ pi(.|obs)``.

    One function per (cfg, act_dim, deterministic): the runs of a program share it (and its compiles).
    """
    actor = networks.Actor(cfg.hidden, act_dim, dtype=jnp.dtype(cfg.matmul_dtype))

    def mean_action(params, obs):
        mean, _ = actor.apply(params, obs)
        return jnp.tanh(mean)

    def sampled_action(params, obs, key):
        mean, log_std = actor.apply(params, obs)
        return networks.sample_action(mean, log_std, key)[0]
    return jax.jit(mean_action if deterministic else sampled_action)


def _check_run_dir(run_dir: str) -> None:
    if not os.path.isdir(run_dir):
        what = "is not a directory" if os.path.exists(run_dir) else "does not exist"
        raise checkpoint.CheckpointError(f"run directory {run_dir} {what}")


def has_checkpoint(run_dir: str) -> bool:
    """Whether ``run_dir`` holds a finished checkpoint."""
    d = checkpoint.checkpoint_dir(run_dir)
    return os.path.isdir(d) and any(
        n.isdigit() and os.path.exists(os.path.join(d, n, "state")) for n in os.listdir(d))


def _actor_from_checkpoint(run_dir: str, run, step: Step):
    """(cfg, labels, r, env_step, actor params of run r) read from a checkpoint."""
    if step == "best":
        raise ConfigError("step 'best' names a policy export; checkpoints are chosen by env step")
    meta, step, stacked = checkpoint.read_actor(run_dir, step)
    cfg = checkpoint.config_from_dict(meta["config"])
    labels = list(meta["labels"])
    r = names.select_run(labels, run)
    return cfg, labels, r, step, jax.tree_util.tree_map(lambda a: a[r], stacked)


def _actor_from_export(run_dir: str, run, step: Step):
    """(cfg, labels, r, env_step, params, eval_return) read from a policy export."""
    labels = policy_export.read_runs(run_dir)
    if labels is None:
        raise policy_export.PolicyError(f"{run_dir} has no policy export ({policy_export.SUBDIR}/)")
    r = names.select_run(labels, run)
    params, meta = policy_export.read(run_dir, policy_export.export_name(run_dir, labels, r), step)
    cfg = checkpoint.config_from_dict(meta["config"])
    return cfg, labels, r, int(meta["env_step"]), params, meta.get("eval_return")


def load_policy(run_dir: str, run: names.RunChoice = None, step: Step = None,
                deterministic: bool = True, source: str = "auto") -> Policy:
    """The trained actor of one run of ``run_dir`` as a :class:`Policy` (a jitted callable).

    ``run``: index, (partial) name such as ``"foda_seed1"``, or a dict of
    label values; None for a single-run program. ``step``: env step of the
    checkpoint / export (None: the newest; ``"best"``: the export with the best
    eval return). ``source``: "checkpoint", "export", or "auto" (the
    checkpoint at ``step`` if there is one, else the export). ``deterministic``: mean action tanh(mu);
    False: ``policy(obs, key)`` samples. Raises a ConfigError subclass (one
    line) for a missing run directory, run, checkpoint or export. With ``step``
    None, a newest checkpoint or export that a training run deletes while it
    is read (``--keep``, ``--keep-policies``) is retried at the new newest one
    (:func:`newest_while_pruned`). A multi-host run's directory reads as one
    program (:func:`host_folders`).
    """
    hosts = host_folders(run_dir)
    if hosts:
        return _load_from_hosts(hosts, run, step, deterministic, source)
    return newest_while_pruned(run_dir, step, lambda: _load_policy(run_dir, run, step, deterministic, source))


def host_folders(run_dir: str) -> List[str]:
    """The ``hostI-of-H/`` folders of a multi-host run's directory (:func:`foda_jax.hostdirs.host_dirs`),
    host 0 first; [] for any other directory, or one with a checkpoint or export of its own."""
    if not os.path.isdir(run_dir) or has_checkpoint(run_dir) or os.path.isdir(policy_export.policies_dir(run_dir)):
        return []
    return hostdirs.host_dirs(run_dir)


def _load_from_hosts(hosts: List[str], run, step: Step, deterministic: bool, source: str) -> Policy:
    """:func:`load_policy` of a multi-host run: ``run`` chosen among every host's runs, its actor
    read from its host's folder; the Policy's index, name and record are the whole program's."""
    per_host = [run_labels(h, step, source) for h in hosts]
    labels = [lab for host in per_host for lab in host]
    g = names.select_run(labels, run)
    host, r = hostdirs.locate([len(x) for x in per_host], g)
    pi = load_policy(hosts[host], run=r, step=step, deterministic=deterministic, source=source)
    return dataclasses.replace(pi, name=names.run_names(labels)[g], run=g,
                               record=records.run_record(pi.cfg, labels, g))


def _load_policy(run_dir: str, run, step: Step, deterministic: bool, source: str) -> Policy:
    """:func:`load_policy`, one try."""
    if source not in SOURCES:
        raise ConfigError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
    _check_run_dir(run_dir)
    chosen = _auto_source(run_dir, step) if source == "auto" else source
    eval_return = None
    if chosen == "checkpoint":
        cfg, labels, r, env_step, params = _actor_from_checkpoint(run_dir, run, step)
    else:
        try:
            cfg, labels, r, env_step, params, eval_return = _actor_from_export(run_dir, run, step)
        except policy_export.PolicyError as e:
            if source == "auto" and has_checkpoint(run_dir) and step not in (None, "best"):
                have = ", ".join(map(str, sorted(checkpoint.open_run(run_dir).all_steps())))
                raise checkpoint.CheckpointError(f"{run_dir} has no checkpoint at env step {step} (it has "
                                                 f"{have}), and {e}") from None
            raise
    source = chosen
    cfg = records.run_config(cfg, labels[r])
    params = jax.device_put(params)
    obs_dim, act_dim = policy_export.actor_sizes(params)
    return Policy(cfg=cfg, label=dict(labels[r]), name=names.run_names(labels)[r], run=r, env_step=env_step,
                  source=source, params=params, deterministic=deterministic,
                  apply=make_apply(actor_config(cfg), act_dim, deterministic), obs_dim=obs_dim, act_dim=act_dim,
                  eval_return=eval_return, record=records.run_record(cfg, labels, r))


def run_labels(run_dir: str, step: Step = None, source: str = "auto") -> List[dict]:
    """The labels of every run of ``run_dir``'s program, from the checkpoint or export
    :func:`load_policy` would read for ``step`` and ``source`` (a multi-host run: every host's, in
    host order)."""
    hosts = host_folders(run_dir)
    if hosts:
        return [lab for h in hosts for lab in run_labels(h, step, source)]
    return newest_while_pruned(run_dir, step, lambda: _run_labels(run_dir, step, source))


def _run_labels(run_dir: str, step: Step, source: str) -> List[dict]:
    """:func:`run_labels`, one try."""
    if source not in SOURCES:
        raise ConfigError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
    _check_run_dir(run_dir)
    source = _auto_source(run_dir, step) if source == "auto" else source
    if source == "export":
        labels = policy_export.read_runs(run_dir)
        if labels is None:
            raise policy_export.PolicyError(f"{run_dir} has no policy export ({policy_export.SUBDIR}/)")
        return labels
    if step == "best":
        raise ConfigError("step 'best' names a policy export; checkpoints are chosen by env step")
    return list(checkpoint.peek(run_dir, step=None if step is None else int(step))["labels"])


def _auto_source(run_dir: str, step: Step) -> str:
    """"checkpoint" if one has ``step`` (None: any), else "export" if the directory has exports.

    ``step`` "best" is always an export's; a step that neither has is
    refused by the checkpoint reader (which lists the steps it has).
    """
    if step == "best":
        return "export"
    if has_checkpoint(run_dir):
        d = checkpoint.checkpoint_dir(run_dir)
        if step is None or os.path.exists(os.path.join(d, str(int(step)), "state")):
            return "checkpoint"  # policies/runs.json is not read: a damaged one blocks no checkpoint
        return "export" if _has_exports(run_dir) else "checkpoint"
    if policy_export.read_runs(run_dir) is not None:
        return "export"
    raise checkpoint.CheckpointError(f"{run_dir} is not a foda_jax run directory: it has neither a "
                                     f"checkpoint ({checkpoint.SUBDIR}/) nor a policy export "
                                     f"({policy_export.SUBDIR}/) nor a multi-host run's hostI-of-H/ folders")


def _has_exports(run_dir: str) -> bool:
    """Whether ``run_dir`` has readable policy exports (a damaged runs.json counts as none)."""
    try:
        return policy_export.read_runs(run_dir) is not None
    except policy_export.PolicyError:
        return False


PRUNE_TRIES = 5


def newest_while_pruned(run_dir: str, step: Step, read: Callable):
    """``read()``, tried again (up to :data:`PRUNE_TRIES` times) while it fails because a writer
    replaced the newest checkpoint or export it chose; ``step`` given: one try only.

    A training run with ``--keep 1`` deletes its newest checkpoint as soon as
    it has saved the next one, so a reader that chose it may find it gone.
    A failure with the directory's listing unchanged is raised as it is; one
    that keeps coming with the listing changing says a writer is pruning.
    """
    if step is not None:
        return read()
    for _ in range(PRUNE_TRIES):
        before = _listing(run_dir)
        try:
            return read()
        except (ConfigError, OSError) as e:
            if _listing(run_dir) == before:
                raise
            last = e
    raise ConfigError(f"{run_dir}: its newest checkpoint or policy export was deleted while it was read, "
                      f"{PRUNE_TRIES} times: a training run is writing and pruning it (--keep, --keep-policies); "
                      f"pass a step it keeps, or read it once the run ends ({str(last).splitlines()[0]})")


def _listing(run_dir: str) -> tuple:
    """The names in ``run_dir``'s checkpoints/ and in each run's policies/ folder: what a pruning
    writer changes."""
    out = []
    for d in (checkpoint.checkpoint_dir(run_dir), policy_export.policies_dir(run_dir)):
        for root, dirs, _ in os.walk(d):
            out.append((root, tuple(sorted(dirs))))
            if root != d:
                dirs[:] = []  # one level below policies/: the runs' export steps
    return tuple(out)
