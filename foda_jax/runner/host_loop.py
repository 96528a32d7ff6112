"""Training on host-stepped envs (family "host", e.g. MetaWorld): the source of :mod:`foda_jax.runner.driver`.

The environment runs on the CPU in Python; everything else is the same jitted
code as the scan loop (:mod:`foda_jax.runner.loop`), driven by the same driver. One program holds R
runs (seeds x methods, a vmap over TrainState): run r owns one host vector
env of ``num_envs`` envs (``HostVecEnv(task, num_envs, seed_r)``), and every
iteration

1. steps all R host envs with the actions computed last iteration,
2. stacks their transitions into [R, num_envs, ...] arrays, and
3. makes ONE jitted, run-vmapped call of ``train.host_step``: insert them,
   learn (ReMERT's running t comes from the host env's t) and compute the
   next actions for every run.

With worker processes on one device the runs go in two halves that take
turns (:func:`_chunk_in_halves`): the workers step one half's envs while the
learner updates the other half, so neither waits for the other all the time.
Each run computes what it does above; only the learner's vmap is over half
the runs (equal to float rounding, ``tests/test_host_loop.py``).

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

import functools
from typing import Dict, Optional

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax.agent import build
from foda_jax.envs.metaworld_env import EVAL_SEED_OFFSET, EnvFactory, metaworld_factory, metaworld_recipe
from foda_jax.envs.wrapper import TRANSITION_DTYPES, Transition
from foda_jax.runner import driver, sharding
from foda_jax.runner.report import logs
from foda_jax.runner.options import RunOptions
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import RunSpec
from foda_jax.runner.workers import LocalEnvs, PiecedEnvs, WorkerEnvs, auto_workers, balanced_pieces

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
        self.group = envs if isinstance(envs, (LocalEnvs, WorkerEnvs, PiecedEnvs)) else LocalEnvs(envs)
        self.envs = getattr(self.group, "envs", None)  # the env objects, when they live in this process
        self.R, self.E = len(self.group.num_envs), int(self.group.num_envs[0])
        self.ep_success = np.zeros((self.R, self.E), bool)
        self._zero_stats()

    def _zero_stats(self):
        z = lambda: np.zeros(self.R, np.float64)  # noqa: E731
        self.ret_sum, self.done, self.succ, self.reward, self.steps = z(), z(), z(), z(), z()

    def reset(self) -> np.ndarray:
        """Reset every env; obs [R, E, obs_dim]."""
        self.ep_success[:] = False
        return np.stack(self.group.reset()).astype(np.float32)

    def step(self, actions: np.ndarray):
        """Step run r's envs with actions[r]; returns (next_obs, Transition, running_t), [R, E, ...]."""
        every = slice(0, self.R)
        self.send(every, actions)
        return self.recv(every)

    def send(self, runs: slice, actions: np.ndarray) -> None:
        """Start stepping the envs of ``runs`` (a slice of the R runs) with ``actions`` [n, E, act]."""
        self.group.send(range(self.R)[runs], list(actions))

    def recv(self, runs: slice):
        """The oldest :meth:`send`'s results, of ``runs``: (next_obs, Transition, running_t) [n, E, ...]."""
        outs = self.group.recv(range(self.R)[runs])
        fields = {f: np.stack([np.asarray(tr[f], dt) for _, tr, _ in outs]) for f, dt in _DTYPES.items()}
        success = np.stack([_success(tr, self.E) for _, tr, _ in outs])
        done = fields["terminated"] | fields["truncated"]
        ep_success = self.ep_success[runs]  # a view: updated in place
        ep_success |= success
        self.ret_sum[runs] += (done * fields["ret"]).sum(1)
        self.succ[runs] += (done & ep_success).sum(1)
        self.done[runs] += done.sum(1)
        self.reward[runs] += fields["reward"].mean(1)
        self.steps[runs] += 1
        ep_success[done] = False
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
               "episodes": self.done.copy(), "reward": self.reward / np.maximum(self.steps, 1)}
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


def _worker_envs(run_spec: RunSpec, num_envs: int, length: int, workers: int, seed_offset: int,
                 halves: bool = False) -> PiecedEnvs:
    """Every run's MetaWorld envs (``num_envs`` a run) cut into equal shares of ``workers``
    processes (:func:`foda_jax.runner.workers.balanced_pieces`); the numbers of unpieced envs.
    ``halves``: each half of the runs (:func:`_chunk_in_halves`) is shared out on its own, so
    that every worker has envs of both halves."""
    task, labels = run_spec.cfg.env, run_spec.labels
    R = len(labels)
    bounds = (0, R // 2, R) if halves else (0, R)
    pieces = [(a + g, start, stop, w) for a, b in zip(bounds, bounds[1:])
              for g, start, stop, w in balanced_pieces([num_envs] * (b - a), workers)]
    recipes = [metaworld_recipe(task, labels[g], stop - start, length, seed_offset, first=start)
               for g, start, stop, _ in pieces]
    return PiecedEnvs(WorkerEnvs(recipes, workers, assign=[w for *_, w in pieces]), [g for g, *_ in pieces])


def _env_groups(run_spec: RunSpec, episode_length: int, env_factory, eval_env_factory,
                workers: Optional[int], eval_episodes: int, halves: bool):
    """The training and evaluation env groups: worker processes for MetaWorld, else in-process.

    ``workers`` None picks :func:`foda_jax.runner.workers.auto_workers` (one per
    CPU); 0 steps in this process. Every worker steps the same number of envs,
    a run's envs split over workers where needed (each half's apart with
    ``halves``). Custom factories (tests, other host envs) always run in-process.
    """
    cfg, length = run_spec.cfg, episode_length
    if env_factory is None and eval_env_factory is None:
        total = run_spec.num_runs * cfg.num_envs
        w = min(auto_workers(total) if workers is None else int(workers), total)
        if w > 0:
            train_envs = _worker_envs(run_spec, cfg.num_envs, length, w, 0, halves)
            try:
                return train_envs, _worker_envs(run_spec, eval_episodes, length, w, EVAL_SEED_OFFSET), w
            except BaseException:
                train_envs.close()
                raise
    env_factory = env_factory or metaworld_factory(cfg.env)
    eval_env_factory = eval_env_factory or metaworld_factory(cfg.env, EVAL_SEED_OFFSET)
    labels = list(enumerate(run_spec.labels))
    return (LocalEnvs([env_factory(r, lab, cfg.num_envs, length) for r, lab in labels]),
            LocalEnvs([eval_env_factory(r, lab, eval_episodes, length) for r, lab in labels]), 0)


def _add(sums: Dict[str, np.ndarray], counts: Dict[str, np.ndarray], m: Dict[str, object]) -> None:
    """Add one iteration's learn metrics ([R] each) to the running sums, NaN left out."""
    for k, v in m.items():
        v = np.asarray(v, np.float64)
        seen = ~np.isnan(v)
        sums[k] = sums.get(k, 0.0) + np.where(seen, v, 0.0)
        counts[k] = counts.get(k, 0) + seen


def _summary(runs: HostRuns, sums, counts) -> Dict[str, np.ndarray]:
    """The chunk's summary: learn metrics averaged over its iterations (NaN where none was seen,
    like :func:`foda_jax.runner.report.logs.chunk_summary`), and the episode statistics."""
    summary = {k: np.where(counts[k] > 0, sums[k] / np.maximum(counts[k], 1), np.nan) for k in sums}
    summary.update(runs.pop_stats())
    return summary


def _chunk(progs: Programs, runs: HostRuns, state, actions, iters: int):
    """``iters`` host iterations, the envs stepped then the learner; returns (state, next
    actions, summary of [R] arrays)."""
    sums: Dict[str, np.ndarray] = {}
    counts: Dict[str, np.ndarray] = {}
    for _ in range(iters):
        next_obs, trans, running_t = runs.step(np.asarray(actions))
        # host arrays go in as they are: one transfer each (onto the mesh, when sharded)
        state, actions, m = progs.step(state, trans, running_t, next_obs)
        actions, m = jax.device_get((actions, m))  # one transfer; the envs need the actions anyway
        _add(sums, counts, m)
    return state, actions, _summary(runs, sums, counts)


@functools.partial(jax.jit, static_argnums=1)
def _split(state, h: int):
    """``state`` [R] as its first ``h`` runs and the rest."""
    return (jax.tree_util.tree_map(lambda x: x[:h], state), jax.tree_util.tree_map(lambda x: x[h:], state))


@jax.jit
def _join(a, b):
    """Two run-stacked states as one, ``a``'s runs first."""
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)


def _chunk_in_halves(progs: Programs, runs: HostRuns, state, actions, iters: int):
    """:func:`_chunk` with the runs in two halves, so that the workers step one half's envs
    while the learner updates the other's. Each run computes what it computes in
    :func:`_chunk` (its env gets the actions of its own state, in the same order); only
    the learner's vmap is over half the runs."""
    halves = (slice(0, runs.R // 2), slice(runs.R // 2, runs.R))
    states, acts = list(_split(state, runs.R // 2)), [np.asarray(actions)[h] for h in halves]
    for x in jax.tree_util.tree_leaves(state):  # as a step's donation would: the buffers are not held twice
        if isinstance(x, jax.Array):
            x.delete()
    for h, a in zip(halves, acts):
        runs.send(h, a)
    sums: Dict[str, np.ndarray] = {}
    counts: Dict[str, np.ndarray] = {}
    for i in range(iters):
        pending = []
        for k, h in enumerate(halves):
            next_obs, trans, running_t = runs.recv(h)  # the other half's learner runs meanwhile
            states[k], a, m = progs.step(states[k], trans, running_t, next_obs)
            pending.append((a, m))
        metrics = []
        for k, h in enumerate(halves):
            a, m = jax.device_get(pending[k])
            acts[k] = np.asarray(a)
            if i + 1 < iters:
                runs.send(h, acts[k])  # its envs step while the learner updates the other half
            metrics.append(m)
        _add(sums, counts, {key: np.concatenate([np.asarray(metrics[0][key]), np.asarray(metrics[1][key])])
                            for key in metrics[0]})
    return _join(*states), np.concatenate(acts), _summary(runs, sums, counts)


def run(run_spec: RunSpec, run_dir: str, options: RunOptions = RunOptions(), ckpt=None, state=None,
        log=print, agent=None, tracker=None, stop=None, env_factory: Optional[EnvFactory] = None,
        eval_env_factory: Optional[EnvFactory] = None) -> Dict[str, object]:
    """Train every run of ``run_spec`` on host envs: :func:`foda_jax.runner.driver.run` with a
    :class:`HostSource`; the same contract as :func:`foda_jax.runner.loop.run`.

    ``env_factory(r, label, num_envs, episode_length)`` builds run r's host
    vector env (default: MetaWorld's ``HostVecEnv`` seeded by the label's seed);
    ``eval_env_factory`` the eval env (default: the same with seed offset
    ``EVAL_SEED_OFFSET``, ``options.eval_episodes`` envs). The default MetaWorld
    envs are stepped in ``options.workers`` processes (None: one per CPU, each
    stepping an equal share of all runs' envs; 0: in this process; the numbers are the same). ``options.devices``
    (None = all, or an int): the learner's run axis is split over that many
    local devices. ``agent``: the built agent (None: built here). Writes what
    the scan loop writes; ``metrics.csv`` adds ``train_success`` / ``eval_success``.
    """
    source = HostSource(run_spec, options, agent, env_factory, eval_env_factory, log)
    return driver.run(run_spec, run_dir, source, options, ckpt=ckpt, state=state, log=log, tracker=tracker,
                      stop=stop)


class HostSource:
    """The host loop's chunks for :func:`foda_jax.runner.driver.run`: R host vector envs (one per
    run, :class:`HostRuns`) stepped with the actions of one jitted, run-vmapped ``train.host_step``
    per iteration, and deterministic episodes on separate eval envs (:func:`evaluate`)."""

    def __init__(self, run_spec: RunSpec, options: RunOptions, agent=None, env_factory: Optional[EnvFactory] = None,
                 eval_env_factory: Optional[EnvFactory] = None, log=print):
        cfg = run_spec.cfg
        self.run_spec = run_spec
        agent = agent if agent is not None else build(cfg)
        self.length = agent.spec.episode_length
        self.chunk_iters = logs.chunk_iters(cfg, options.chunk_steps)
        devs = sharding.resolve_devices(options.devices, run_spec.num_runs)
        self.progs = Programs(agent, mesh=sharding.run_mesh(devs) if len(devs) > 1 else None)
        # two halves of the runs take turns with the workers and the learner: on one device, with
        # worker processes (in this process the envs and the learner share its cores anyway)
        halves = run_spec.num_runs >= 2 and self.progs.mesh is None and options.workers != 0
        train_envs, self.eval_envs, w = _env_groups(run_spec, self.length, env_factory, eval_env_factory,
                                                    options.workers, options.eval_episodes, halves)
        self.halves = halves and w > 0
        if w:
            log(f"host envs: {run_spec.num_runs} run(s) stepped in {w} worker process(es)"
                + (", in two halves that take turns with the learner" if self.halves else ""))
        self.runs, self.actions = HostRuns(train_envs), None

    def init(self, state):
        """``state`` (a restored one) or fresh states, with the first actions on freshly reset envs
        (host simulators cannot be saved: a resumed run's episodes restart)."""
        spec = self.run_spec
        state = state if state is not None else self.progs.host_init(spec.keys, spec.hypers)
        state, self.actions = self.progs.act(state, self.runs.reset())
        return state

    def prepare(self, state, it: int, total: int, log) -> None:
        """Nothing: one jitted step serves every chunk."""

    def chunk(self, state, it: int, n: int):
        """``n`` host iterations; (state, summary, None, "host"): one jitted step per iteration
        whatever the chunk's length, so only the first chunk compiles. ``eval_success`` is NaN
        until an evaluation fills it."""
        chunk = _chunk_in_halves if self.halves else _chunk
        state, self.actions, summary = chunk(self.progs, self.runs, state, self.actions, n)
        summary["eval_success"] = np.full(self.run_spec.num_runs, np.nan)
        return state, summary, None, "host"

    def evaluate(self, state, it: int, env_steps: int):
        """Deterministic episodes on the eval envs: (returns [R], {"eval_success": [R]})."""
        returns, success = evaluate(self.progs, self.eval_envs, state.actor.params, self.length)
        return returns, {"eval_success": success}

    def close(self) -> None:
        """Close the training and evaluation envs (and their worker processes)."""
        try:
            self.runs.close()
        finally:
            self.eval_envs.close()
