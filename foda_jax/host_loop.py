"""Training loop for host-stepped envs (family "host", e.g. MetaWorld).

The environment runs on the CPU in Python; everything else is the same jitted
code as the pure-JAX driver (:mod:`foda_jax.driver`). One program holds R
runs (seeds x methods, a vmap over TrainState): run r owns one host vector
env of ``num_envs`` envs (``HostVecEnv(task, num_envs, seed_r)``), and every
iteration

1. steps all R host envs with the actions computed last iteration,
2. stacks their transitions into [R, num_envs, ...] arrays, and
3. makes ONE jitted, run-vmapped call that inserts them (``train.insert``),
   runs ``train.learn_many`` (ReMERT's running t comes from the host env's t)
   and computes the next actions (``train.act``) for every run.

The order of key splits and step counts equals ``train.update``, so with a
host env that reproduces a jittable env, the host loop trains exactly like
the scan. Evaluation runs ``eval_episodes`` deterministic (mean-action)
episodes per run on a separate host env; MetaWorld's success flag is logged
as ``train_success`` / ``eval_success``: the fraction of episodes with
success at any step. Metrics go to the driver's ``metrics.csv`` format.

Resuming restores the TrainState (networks, optimisers, buffer); host
simulators cannot be saved, so their episodes restart from fresh resets.
"""
from __future__ import annotations

import functools
import json
import os
import sys
import time
from typing import Callable, Dict, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import driver
from foda_jax import train as T
from foda_jax.agent import Agent, build
from foda_jax.envs.wrapper import Transition
from foda_jax.host_workers import LocalEnvs, WorkerEnvs, auto_workers

# Transition fields and the dtypes the replay buffer stores (train.example_transition).
_DTYPES = dict(obs=np.float32, action=np.float32, reward=np.float32, next_obs=np.float32,
               terminated=np.bool_, truncated=np.bool_, t=np.int32, ret=np.float32, s0=np.float32)
EVAL_SEED_OFFSET = 1_000_003  # eval envs use seed + this (disjoint from training envs)
EnvFactory = Callable[[int, Dict[str, object], int, int], object]  # (run, label, num_envs, episode_length)


def act_step(ag: Agent, st: T.TrainState, obs: jax.Array):
    """Split the run's key and pick actions for obs [E, obs] as ``train.update`` does."""
    key, k_act = jax.random.split(st.key)
    explore = st.step * ag.cfg.num_envs < ag.cfg.warmup_steps
    return st.replace(key=key), T.act(ag, st.actor.params, obs, k_act, explore)


def host_step(ag: Agent, st: T.TrainState, trans: Transition, running_t: jax.Array,
              next_obs: jax.Array, run_axis=None):
    """Insert one host transition batch, learn, count the step, act on ``next_obs``.

    Returns (state, next actions [E, act], learn metrics). ``run_axis`` as in
    :func:`foda_jax.train.update`.
    """
    st = st.replace(replay=T.insert(ag, st.replay, trans))
    st, m = T.learn_many(ag, st, running_t, run_axis)
    st = st.replace(step=st.step + 1)
    st, actions = act_step(ag, st, next_obs)
    return st, actions, m


class HostPrograms:
    """The jitted, run-vmapped functions of the host loop (compiled once each).

    ``mesh`` (a :func:`foda_jax.sharding.run_mesh` of several devices) splits
    the run axis over its devices: each program runs inside a ``shard_map``,
    every device on its own runs (no cross-device collective), and host
    arrays passed in are placed on the mesh first. None: one device.
    """

    def __init__(self, ag: Agent, mesh=None):
        # lax.map, not vmap: the same states, but XLA compiles flax's initialisers
        # for one run (about 3x faster to compile than their batched form on CPU).
        one = lambda kh: T.init_state(ag, *kh).replace(env=None)  # noqa: E731
        init = lambda keys, hypers: jax.lax.map(one, (keys, hypers))  # noqa: E731
        act = jax.vmap(lambda st, o: act_step(ag, st, o))
        step = jax.vmap(lambda st, tr, rt, o: host_step(ag, st, tr, rt, o, T.RUN_AXIS), axis_name=T.RUN_AXIS)
        mean_action = jax.vmap(lambda p, o: jnp.tanh(ag.actor.apply(p, o)[0]))
        wrap = functools.partial(_run_sharded, mesh)
        self.init, self.act = wrap(init), wrap(act, donate=True)
        self.step, self.mean_action = wrap(step, donate=True), wrap(mean_action)


def _run_sharded(mesh, fn, donate: bool = False):
    """``jax.jit`` of ``fn`` (first argument donated when ``donate``); with a ``mesh``, each
    device runs its own runs of every run-stacked argument (shard_map), host arrays placed first."""
    from foda_jax import sharding

    donate_argnums = 0 if donate else ()
    if mesh is None:
        return jax.jit(fn, donate_argnums=donate_argnums)
    spec = jax.sharding.PartitionSpec(sharding.AXIS)  # a prefix of every argument and of the output
    local = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    return sharding.sharded_jit(local, mesh, donate_argnums=donate_argnums)


def _success(trans: Dict[str, object], n: int) -> np.ndarray:
    """The per-env success flags of a host transition dict (False if the env has none)."""
    s = trans.get("success")
    if s is None:
        s = (trans.get("info") or {}).get("success")
    return np.zeros(n, bool) if s is None else np.asarray(s, bool).reshape(n)


class HostRuns:
    """R host vector envs (one per run) stepped together, with episode statistics.

    ``envs``: a list of env objects (stepped in this process) or a group from
    :mod:`foda_jax.host_workers` (e.g. ``WorkerEnvs``: stepped in worker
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


def evaluate(progs: HostPrograms, eval_envs, actor_params, episode_length: int):
    """Deterministic episodes, one per env of each run's eval env: (returns [R], success [R]).

    ``eval_envs``: a list of env objects or a :mod:`foda_jax.host_workers`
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


def metaworld_recipe(task: str, label: Dict[str, object], num_envs: int, episode_length: int,
                     seed_offset: int = 0):
    """Run ``label``'s MetaWorld env as a picklable (constructor, args) pair (its seed plus the offset)."""
    from foda_jax.envs.metaworld_env import HostVecEnv

    return HostVecEnv, (task, int(num_envs), int(label["seed"]) + seed_offset, int(episode_length))


def metaworld_factory(task: str, seed_offset: int = 0) -> EnvFactory:
    """Env factory: run r gets ``HostVecEnv(task, num_envs, seed_r + seed_offset, episode_length)``."""
    def factory(r, label, num_envs, episode_length):
        """Run r's host env: its label's seed plus the offset."""
        ctor, args = metaworld_recipe(task, label, num_envs, episode_length, seed_offset)
        return ctor(*args)
    return factory


def _env_groups(spec: driver.RunSpec, L: int, env_factory, eval_env_factory, workers: Optional[int]):
    """The training and evaluation env groups: worker processes for MetaWorld, else in-process.

    ``workers`` None picks :func:`host_workers.auto_workers`; 0 steps in this
    process. Custom factories (tests, other host envs) always run in-process.
    """
    cfg = spec.cfg
    if env_factory is None and eval_env_factory is None:
        w = auto_workers(spec.num_runs) if workers is None else int(workers)
        if w > 0:
            recipes = lambda n, off: [metaworld_recipe(cfg.env, lab, n, L, off) for lab in spec.labels]  # noqa: E731
            train_envs = WorkerEnvs(recipes(cfg.num_envs, 0), w)
            try:
                return train_envs, WorkerEnvs(recipes(cfg.eval_episodes, EVAL_SEED_OFFSET), w), w
            except BaseException:
                train_envs.close()
                raise
    env_factory = env_factory or metaworld_factory(cfg.env)
    eval_env_factory = eval_env_factory or metaworld_factory(cfg.env, EVAL_SEED_OFFSET)
    return (LocalEnvs([env_factory(r, lab, cfg.num_envs, L) for r, lab in enumerate(spec.labels)]),
            LocalEnvs([eval_env_factory(r, lab, cfg.eval_episodes, L) for r, lab in enumerate(spec.labels)]), 0)


def _chunk(progs, runs: HostRuns, state, actions, iters: int):
    """``iters`` host iterations; returns (state, next actions, summary of [R] arrays).

    Learn metrics are averaged over the chunk's iterations, ignoring NaN (the
    value before learning starts), like the driver's ``chunk_summary``.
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


def run(spec: driver.RunSpec, run_dir: str, eval_every: int = 5_000, progress: bool = True,
        ckpt=None, state=None, log=print, env_factory: Optional[EnvFactory] = None,
        eval_env_factory: Optional[EnvFactory] = None, workers: Optional[int] = None,
        devices=None) -> Dict[str, object]:
    """Train every run of ``spec`` on host envs; same contract as :func:`driver.run`.

    ``env_factory(r, label, num_envs, episode_length)`` builds run r's host
    vector env (default: MetaWorld's ``HostVecEnv`` seeded by the label's seed);
    ``eval_env_factory`` the eval env (default: the same with seed offset
    ``EVAL_SEED_OFFSET``, ``cfg.eval_episodes`` envs). The default MetaWorld
    envs are stepped in ``workers`` processes (None: one per run up to the
    CPU count; 0: in this process; the numbers are the same). ``devices``
    (None = all, or an int): the learner's run axis is split over that many
    local devices, as in :func:`driver.run`. Writes ``metrics.csv``
    (adds ``train_success`` / ``eval_success``), ``timing.csv`` (as the
    driver's: chunk, evaluation and save seconds per chunk) and ``summary.json``.
    """
    cfg = spec.cfg
    ag = build(cfg)
    L = ag.spec.episode_length
    os.makedirs(run_dir, exist_ok=True)
    iters_total = max(1, cfg.total_steps // cfg.num_envs)
    chunk_iters = max(1, min(cfg.chunk_steps // cfg.num_envs, iters_total))
    progs = HostPrograms(ag, _mesh(devices, spec.num_runs))
    train_envs, eval_envs, w = _env_groups(spec, L, env_factory, eval_env_factory, workers)
    if w:
        log(f"host envs: {spec.num_runs} run(s) stepped in {w} worker process(es)")
    runs = HostRuns(train_envs)
    resumed = state is not None
    state = state if resumed else progs.init(spec.keys, spec.hypers)
    state, actions = progs.act(state, runs.reset())
    logger = driver.Logger(run_dir, spec.labels, append=resumed)
    it = int(np.asarray(state.step).reshape(-1)[0])
    t0, it0, evals, curve, steady = time.time(), it, None, ([], []), driver.SteadyRate()
    try:
        while it < iters_total:
            n = min((it // chunk_iters + 1) * chunk_iters, iters_total) - it  # chunks end on multiples
            t1 = time.time()
            state, actions, summary = _chunk(progs, runs, state, actions, n)
            it += n
            env_steps, t2 = it * cfg.num_envs, time.time()
            due = env_steps // eval_every != (env_steps - n * cfg.num_envs) // eval_every
            evals = _check_and_eval(progs, spec, state, summary, env_steps, logger,
                                    eval_envs if due or it >= iters_total else None, L, curve, log)
            t3 = time.time()
            if progress:
                _progress(env_steps, iters_total * cfg.num_envs, (it - it0) * cfg.num_envs * spec.num_runs, t0)
            saved = ckpt is not None and ckpt.maybe_save(env_steps, state, force=it >= iters_total)
            steps, save_s = n * cfg.num_envs * spec.num_runs, time.time() - t3 if saved else 0.0
            logger.timing(env_steps, steps, t2 - t1, t3 - t2, save_s)
            # one jitted step per iteration whatever the chunk's length: only the first chunk compiles
            steady.add("host", steps, t2 - t1, t3 - t2, save_s, evaluated=evals is not None)
    finally:
        logger.close()
        runs.close()
        eval_envs.close()
    return _finish(run_dir, spec, state, evals, curve, time.time() - t0,
                   (it - it0) * cfg.num_envs * spec.num_runs, steady.rate(), log)


def _progress(env_steps: int, total: int, steps_all_runs: int, t0: float) -> None:
    """One stderr line per chunk: env steps per run so far, and env-steps/s over all runs."""
    rate = steps_all_runs / max(time.time() - t0, 1e-9)
    print(f"[host] {env_steps}/{total} env steps per run, {rate:,.0f} env-steps/s (all runs)", file=sys.stderr)


def _mesh(devices, num_runs: int):
    """The device mesh for ``devices`` runs' worth of programs, or None for a single device."""
    from foda_jax import sharding

    devs = sharding.resolve_devices(devices, num_runs)
    return sharding.run_mesh(devs) if len(devs) > 1 else None


def _check_and_eval(progs, spec, state, summary, env_steps, logger, eval_envs, L, curve, log):
    """Stop on non-finite losses, evaluate if ``eval_envs`` is given, write the chunk's rows."""
    summary["eval_success"] = np.full(spec.num_runs, np.nan)
    msg = driver.nonfinite_message(np.asarray(state.nonfinite), spec.labels, env_steps)
    if msg is not None:
        logger.write(env_steps, summary, None)
        raise driver.NonFiniteError(msg)
    evals = None
    if eval_envs is not None:
        evals, summary["eval_success"] = evaluate(progs, eval_envs, state.actor.params, L)
        curve[0].append(env_steps), curve[1].append(float(np.mean(evals)))
        log(f"env_steps {env_steps:>9d}  eval_return {np.mean(evals):9.2f}  "
            f"eval_success {np.mean(summary['eval_success']):.2f} ({spec.num_runs} runs)")
    logger.write(env_steps, summary, evals)
    return evals


def _finish(run_dir, spec, state, evals, curve, wall, steps, steady, log) -> Dict[str, object]:
    """Print the curve, write summary.json, return the driver-style summary dict."""
    if curve[0]:
        log(driver.ascii_curve(*curve))
    summary = {"final_eval": [float(x) for x in evals] if evals is not None else None,
               "wall_s": wall, "env_steps_per_s": steps / max(wall, 1e-9), "steady_env_steps_per_s": steady}
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"labels": spec.labels, **summary}, f, indent=1, default=str)
    return {"state": state, **summary}
