"""Training loop for host-stepped envs (family "host", e.g. MetaWorld).

The environment runs on the CPU in Python; everything else is the same jitted
code as the scan loop (:mod:`foda_jax.runner.loop`). One program holds R
runs (seeds x methods, a vmap over TrainState): run r owns one host vector
env of ``num_envs`` envs (``HostVecEnv(task, num_envs, seed_r)``), and every
iteration

1. steps all R host envs with the actions computed last iteration,
2. stacks their transitions into [R, num_envs, ...] arrays, and
3. makes ONE jitted, run-vmapped call of ``train.host_step``: insert them,
   learn (ReMERT's running t comes from the host env's t) and compute the
   next actions for every run.

The order of key splits and step counts equals ``train.update``, so with a
host env that reproduces a jittable env, the host loop trains exactly like
the scan. Evaluation runs ``eval_episodes`` deterministic (mean-action)
episodes per run on a separate host env; MetaWorld's success flag is logged
as ``train_success`` / ``eval_success``: the fraction of episodes with
success at any step. Metrics go to the scan loop's ``metrics.csv`` format.

Resuming restores the TrainState (networks, optimisers, buffer); host
simulators cannot be saved, so their episodes restart from fresh resets.
"""
from __future__ import annotations

import os
import time
from typing import Dict, Optional

import jax
import numpy as np

from foda_jax.agent import build
from foda_jax.envs.metaworld_env import EVAL_SEED_OFFSET, EnvFactory, metaworld_factory, metaworld_recipe
from foda_jax.envs.wrapper import TRANSITION_DTYPES, Transition
from foda_jax.runner import diverge, logs, sharding
from foda_jax.runner.logs import Logger, NonFiniteError, SteadyRate
from foda_jax.runner.options import RunOptions
from foda_jax.runner.policy_export import Exporter
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import RunSpec
from foda_jax.runner.workers import LocalEnvs, WorkerEnvs, auto_workers

# The numpy dtypes of the host transitions, those the replay buffer stores.
_DTYPES = {field: np.dtype(dtype) for field, dtype in TRANSITION_DTYPES.items()}


def _success(trans: Dict[str, object], n: int) -> np.ndarray:
    """The per-env success flags of a host transition dict (False if the env has none)."""
    s = trans.get("success")
    if s is None:
        s = (trans.get("info") or {}).get("success")
    return np.zeros(n, bool) if s is None else np.asarray(s, bool).reshape(n)


class HostRuns:
    """R host vector envs (one per run) stepped together, with episode statistics.

    ``envs``: a list of env objects (stepped in this process) or a group from
    :mod:`foda_jax.runner.workers` (e.g. ``WorkerEnvs``: stepped in worker
    processes at the same time); the numbers are the same either way.
    """

    def __init__(self, envs):
        self.group = envs if isinstance(envs, (LocalEnvs, WorkerEnvs)) else LocalEnvs(envs)
        self.envs = getattr(self.group, "envs", None)  # the env objects, when they live in this process
        self.R, self.E = len(self.group.num_envs), int(self.group.num_envs[0])
        self.ep_success = np.zeros((self.R, self.E), bool)
        self._zero_stats()

    def _zero_stats(self):
        z = lambda: np.zeros(self.R, np.float64)  # noqa: E731
        self.ret_sum, self.done, self.succ, self.reward, self.steps = z(), z(), z(), z(), 0

    def reset(self) -> np.ndarray:
        """Reset every env; obs [R, E, obs_dim]."""
        self.ep_success[:] = False
        return np.stack(self.group.reset()).astype(np.float32)

    def step(self, actions: np.ndarray):
        """Step run r's envs with actions[r]; returns (next_obs, Transition, running_t), [R, E, ...]."""
        outs = self.group.step(actions)
        fields = {f: np.stack([np.asarray(tr[f], dt) for _, tr, _ in outs]) for f, dt in _DTYPES.items()}
        success = np.stack([_success(tr, self.E) for _, tr, _ in outs])
        done = fields["terminated"] | fields["truncated"]
        self.ep_success |= success
        self.ret_sum += (done * fields["ret"]).sum(1)
        self.succ += (done & self.ep_success).sum(1)
        self.done += done.sum(1)
        self.reward += fields["reward"].mean(1)
        self.steps += 1
        self.ep_success[done] = False
        running_t = np.stack([t for _, _, t in outs])
        return np.stack([o for o, _, _ in outs]).astype(np.float32), Transition(**fields), running_t

    def close(self) -> None:
        """Close the envs (and stop their worker processes, if any)."""
        self.group.close()

    def pop_stats(self) -> Dict[str, np.ndarray]:
        """Per-run train statistics since the last call: return, success, episodes, reward."""
        d = np.maximum(self.done, 1)
        out = {"train_return": np.where(self.done > 0, self.ret_sum / d, np.nan),
               "train_success": np.where(self.done > 0, self.succ / d, np.nan),
               "episodes": self.done.copy(), "reward": self.reward / max(self.steps, 1)}
        self._zero_stats()
        return out


def evaluate(progs: Programs, eval_envs, actor_params, episode_length: int):
    """Deterministic episodes, one per env of each run's eval env: (returns [R], success [R]).

    ``eval_envs``: a list of env objects or a :mod:`foda_jax.runner.workers`
    group. Each env counts reward and success up to its first episode end.
    """
    runs = HostRuns(eval_envs)
    obs = runs.reset()
    alive = np.ones((runs.R, runs.E), bool)
    total = np.zeros((runs.R, runs.E))
    success = np.zeros((runs.R, runs.E), bool)
    for _ in range(episode_length):
        actions = np.asarray(progs.mean_action(actor_params, obs))
        outs = runs.group.step(actions)
        obs = np.stack([o for o, _, _ in outs]).astype(np.float32)
        for r, (_, tr, _) in enumerate(outs):
            total[r] += alive[r] * np.asarray(tr["reward"])
            success[r] |= alive[r] & _success(tr, runs.E)
            alive[r] &= ~(np.asarray(tr["terminated"]) | np.asarray(tr["truncated"]))
        if not alive.any():
            break
    return total.mean(1), success.mean(1)


def _env_groups(run_spec: RunSpec, episode_length: int, env_factory, eval_env_factory,
                workers: Optional[int], eval_episodes: int):
    """The training and evaluation env groups: worker processes for MetaWorld, else in-process.

    ``workers`` None picks :func:`foda_jax.runner.workers.auto_workers`; 0
    steps in this process. Custom factories (tests, other host envs) always
    run in-process.
    """
    cfg, length = run_spec.cfg, episode_length
    if env_factory is None and eval_env_factory is None:
        w = auto_workers(run_spec.num_runs) if workers is None else int(workers)
        if w > 0:
            recipes = lambda n, off: [metaworld_recipe(cfg.env, lab, n, length, off)  # noqa: E731
                                      for lab in run_spec.labels]
            train_envs = WorkerEnvs(recipes(cfg.num_envs, 0), w)
            try:
                return train_envs, WorkerEnvs(recipes(eval_episodes, EVAL_SEED_OFFSET), w), w
            except BaseException:
                train_envs.close()
                raise
    env_factory = env_factory or metaworld_factory(cfg.env)
    eval_env_factory = eval_env_factory or metaworld_factory(cfg.env, EVAL_SEED_OFFSET)
    labels = list(enumerate(run_spec.labels))
    return (LocalEnvs([env_factory(r, lab, cfg.num_envs, length) for r, lab in labels]),
            LocalEnvs([eval_env_factory(r, lab, eval_episodes, length) for r, lab in labels]), 0)


def _chunk(progs: Programs, runs: HostRuns, state, actions, iters: int):
    """``iters`` host iterations; returns (state, next actions, summary of [R] arrays).

    Learn metrics are averaged over the chunk's iterations, ignoring NaN (the
    value before learning starts), like :func:`foda_jax.runner.logs.chunk_summary`.
    """
    sums: Dict[str, np.ndarray] = {}
    counts: Dict[str, np.ndarray] = {}
    for _ in range(iters):
        next_obs, trans, running_t = runs.step(np.asarray(actions))
        # host arrays go in as they are: one transfer each (onto the mesh, when sharded)
        state, actions, m = progs.step(state, trans, running_t, next_obs)
        actions, m = jax.device_get((actions, m))  # one transfer; the envs need the actions anyway
        for k, v in m.items():
            v = np.asarray(v, np.float64)
            seen = ~np.isnan(v)
            sums[k] = sums.get(k, 0.0) + np.where(seen, v, 0.0)
            counts[k] = counts.get(k, 0) + seen
    summary = {k: np.where(counts[k] > 0, sums[k] / np.maximum(counts[k], 1), np.nan) for k in sums}
    summary.update(runs.pop_stats())
    return state, actions, summary


def run(run_spec: RunSpec, run_dir: str, options: RunOptions = RunOptions(), ckpt=None, state=None,
        log=print, agent=None, tracker=None, stop=None, env_factory: Optional[EnvFactory] = None,
        eval_env_factory: Optional[EnvFactory] = None) -> Dict[str, object]:
    """Train every run of ``run_spec`` on host envs; same contract as :func:`foda_jax.runner.loop.run`.

    ``env_factory(r, label, num_envs, episode_length)`` builds run r's host
    vector env (default: MetaWorld's ``HostVecEnv`` seeded by the label's seed);
    ``eval_env_factory`` the eval env (default: the same with seed offset
    ``EVAL_SEED_OFFSET``, ``options.eval_episodes`` envs). The default MetaWorld
    envs are stepped in ``options.workers`` processes (None: one per run up to the
    CPU count; 0: in this process; the numbers are the same). ``options.devices``
    (None = all, or an int): the learner's run axis is split over that many
    local devices. ``agent``: the built agent (None: built here).
    ``tracker``, ``stop`` and the other ``options`` (a diverged
    run is frozen, :mod:`foda_jax.runner.diverge`) as in the scan loop. Writes
    ``metrics.csv`` (adds ``train_success`` / ``eval_success``),
    ``timing.csv`` (chunk, evaluation and save seconds per chunk), the
    TensorBoard events, the policy exports and ``summary.json``; a progress
    bar (``options.progress``) shows the steady rate and the time left.
    """
    cfg = run_spec.cfg
    agent = agent if agent is not None else build(cfg)
    length = agent.spec.episode_length
    os.makedirs(run_dir, exist_ok=True)
    total, chunk = logs.iters_total(cfg), logs.chunk_iters(cfg, options.chunk_steps)
    devs = sharding.resolve_devices(options.devices, run_spec.num_runs)
    progs = Programs(agent, mesh=sharding.run_mesh(devs) if len(devs) > 1 else None)
    train_envs, eval_envs, w = _env_groups(run_spec, length, env_factory, eval_env_factory, options.workers,
                                           options.eval_episodes)
    if w:
        log(f"host envs: {run_spec.num_runs} run(s) stepped in {w} worker process(es)")
    runs = HostRuns(train_envs)
    resumed = state is not None
    state = state if resumed else progs.host_init(run_spec.keys, run_spec.hypers)
    state, actions = progs.act(state, runs.reset())
    logger = Logger(run_dir, run_spec.labels, append=resumed, cfg=cfg, tracker=tracker, say=log)
    export = Exporter(run_dir, cfg, run_spec.labels, options.keep_policies)
    it = int(np.asarray(state.step).reshape(-1)[0])
    t0, it0, evals, curve, steady = time.time(), it, None, logs.GroupCurve(run_spec.labels), SteadyRate()
    bar = logs.progress_bar(options.progress, total * cfg.num_envs, it * cfg.num_envs, run_spec.num_runs)
    if bar is not None and log is print:
        log = bar.write
    watch = diverge.Watch(run_spec.labels, state, options.stop_on_diverge, log)
    poison_runs = diverge.poison_runs(options, run_spec.num_runs)  # the NaN test hook's runs, or None
    try:
        while it < total:
            if stop is not None:
                stop.check(ckpt, it * cfg.num_envs, state)
            if poison_runs is not None and it * cfg.num_envs >= options.debug_nan_at_step:  # the NaN test hook, once
                state, poison_runs = diverge.poison(state, poison_runs), None
            n = logs.chunk_length(it, chunk, total)
            t1 = time.time()
            state, actions, summary = _chunk(progs, runs, state, actions, n)
            it += n
            env_steps, t2 = it * cfg.num_envs, time.time()
            due = logs.eval_due(env_steps - n * cfg.num_envs, env_steps, options.eval_every) or it >= total
            evals = _check_and_eval(progs, run_spec, state, summary, (env_steps, n), logger,
                                    eval_envs if due else None, length, curve, log, (watch, ckpt))
            if evals is not None:
                export(env_steps, state.actor.params, evals)
            t3 = time.time()
            steps = n * cfg.num_envs * run_spec.num_runs
            save_s = logger.save_and_time(ckpt, env_steps, state, it >= total, steps, t2 - t1, t3 - t2)
            # one jitted step per iteration whatever the chunk's length: only the first chunk compiles
            steady.add("host", steps, t2 - t1, t3 - t2, save_s, evaluated=evals is not None)
            logs.advance(bar, n * cfg.num_envs, steady.rate())
    finally:
        if bar is not None:
            bar.close()
        logger.close()
        runs.close()
        eval_envs.close()
    if curve.xs:
        log(curve.text())
    wall = time.time() - t0
    summary = logs.write_summary(run_dir, run_spec.labels, evals, wall,
                                 (it - it0) * cfg.num_envs * run_spec.num_runs, steady.rate(), watch.known)
    return {"state": state, **summary}


def _check_and_eval(progs, run_spec, state, summary, steps, logger, eval_envs, episode_length, curve, log,
                    watch_ckpt):
    """Report diverged runs (stop if all have: :meth:`diverge.Watch.check`), evaluate if
    ``eval_envs`` is given, write the chunk's rows. ``steps``: (env step, the chunk's iterations);
    ``watch_ckpt``: (the :class:`diverge.Watch`, the checkpointer or None)."""
    (env_steps, n), (watch, ckpt) = steps, watch_ckpt
    summary["eval_success"] = np.full(run_spec.num_runs, np.nan)
    num_envs = run_spec.cfg.num_envs
    try:
        at = watch.check(state, env_steps // num_envs - n, num_envs, None, lambda: diverge.last_good(ckpt))
    except NonFiniteError:
        logger.write(env_steps, summary, None, watch.known)
        raise
    evals = None
    if eval_envs is not None:
        evals, summary["eval_success"] = evaluate(progs, eval_envs, state.actor.params, episode_length)
        curve.add(env_steps, evals)
        log(logs.eval_line(env_steps, run_spec.labels, evals))
        log(logs.eval_line(env_steps, run_spec.labels, summary["eval_success"], "eval_success"))
    logger.write(env_steps, summary, evals, at)
    return evals
