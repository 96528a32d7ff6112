"""Host vector envs stepped side by side in worker processes.

The host loop (:mod:`foda_jax.runner.host_loop`) steps R host vector envs, one per
run, every iteration. MetaWorld's envs are Python over CPU MuJoCo
(``docs/performance.md``), so stepping them one after
another in one process makes a MetaWorld program CPU-bound. Two
interchangeable groups of envs:

* :class:`LocalEnvs`: the env objects themselves, stepped in turn (any env
  object with ``num_envs``, ``t``, ``reset()``, ``step(actions)``);
* :class:`WorkerEnvs`: each env built from a picklable *recipe*
  ``(constructor, args)`` inside one of W worker processes (started with
  ``spawn``, never ``fork``, as the parent holds JAX's threads); a step sends
  every worker its envs' actions, then collects the replies, so the workers
  step at the same time;
* :class:`PiecedEnvs`: each run's vector env cut into pieces
  (:func:`balanced_pieces`) so that every worker steps the same number of
  envs, whatever the run count: 20 runs of 80 envs on 16 workers step 100
  envs a worker, not 160 on the four workers that would hold two runs.

gymnasium's ``AsyncVectorEnv`` would run one process per env, R x (training
+ evaluation envs) of them; this pool bounds them to the worker count
(``docs/environments.md``). Both groups give the same numbers: each env
keeps its own random streams, and a worker runs exactly the calls the parent
would have run. A worker's error
comes back as a RuntimeError naming the env and the worker's message.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
from typing import Any, Callable, List, Optional, Sequence, Tuple

import numpy as np

Recipe = Tuple[Callable[..., Any], Tuple[Any, ...]]  # (constructor, args): builds one host vector env


class LocalEnvs:
    """Host vector envs stepped one after another in this process."""

    def __init__(self, envs: Sequence[Any]):
        self.envs = list(envs)
        self.num_envs = [int(e.num_envs) for e in self.envs]
        self._sent: List[Tuple[List[int], list]] = []  # steps sent, not yet received

    def reset(self) -> List[np.ndarray]:
        """Reset every env; a list of obs [num_envs_i, obs_dim]."""
        return [np.asarray(e.reset()) for e in self.envs]

    def step(self, actions: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """Step env i with actions[i]; a list of (next obs, transition dict, t after the step)."""
        return self.step_some(range(len(self.envs)), actions)

    def step_some(self, which: Sequence[int], actions: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """Step env ``which[j]`` with ``actions[j]``; their (next obs, transition dict, t), in that order."""
        out = []
        for i, a in zip(which, actions):
            obs, tr = self.envs[i].step(a)
            out.append((obs, tr, np.asarray(self.envs[i].t, np.int32)))
        return out

    def send(self, which: Sequence[int], actions: Sequence[np.ndarray]) -> None:
        """Start stepping envs ``which`` (here: step them now); :meth:`recv` returns the results."""
        self._sent.append((list(which), self.step_some(which, actions)))

    def recv(self, which: Sequence[int]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """The results of the oldest :meth:`send` (which must have been of envs ``which``)."""
        sent, out = self._sent.pop(0)
        if sent != list(which):
            raise RuntimeError(f"recv of envs {list(which)} before that of envs {sent}, sent first")
        return out

    def close(self) -> None:
        """Close every env that can be closed."""
        for e in self.envs:
            getattr(e, "close", lambda: None)()


def _serve(conn, recipes: Sequence[Recipe]) -> None:
    """A worker's loop: build its envs, then answer reset / step / close until told to stop.

    SIGINT and SIGTERM (a Ctrl-C or a scheduler reaches the whole process
    group) are ignored: the parent stops the run at a chunk boundary and
    closes its workers; a parent that dies ends them through EOF.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        group = LocalEnvs([ctor(*args) for ctor, args in recipes])
        conn.send(("ok", group.num_envs))
        while True:
            cmd, data = conn.recv()
            if cmd == "close":
                group.close()
                conn.send(("ok", None))
                return
            conn.send(("ok", group.reset() if cmd == "reset" else group.step_some(*data)))
    except EOFError:  # the parent went away
        return
    except Exception as e:  # noqa: BLE001 - sent back to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))


class WorkerEnvs:
    """Host vector envs built from recipes and stepped in ``workers`` processes.

    Env i lives in worker ``assign[i]`` (default ``i % workers``); the lists in
    and out keep the envs' order, as :class:`LocalEnvs` does.
    """

    def __init__(self, recipes: Sequence[Recipe], workers: int, assign: Optional[Sequence[int]] = None):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        ctx = mp.get_context("spawn")
        self.n = len(recipes)
        assign = [i % min(int(workers), self.n) for i in range(self.n)] if assign is None else list(assign)
        self.W = max(assign) + 1
        self.slots = [[i for i in range(self.n) if assign[i] == w] for w in range(self.W)]
        self._local = {i: j for slots in self.slots for j, i in enumerate(slots)}  # env -> index in its worker
        self.conns, self.procs = [], []
        for w in range(self.W):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child, [recipes[i] for i in self.slots[w]]), daemon=True)
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)
        self._sent: List[Tuple[List[int], List[List[int]]]] = []  # steps sent, not yet received
        sizes = self._gather(None, self.slots)  # waits for every worker to build its envs
        self.num_envs = [sizes[i] for i in range(self.n)]

    def _gather(self, sent: Optional[str], mine: Sequence[Sequence[int]]) -> List[Any]:
        """The replies of the workers with envs in ``mine[w]``, by env index (None elsewhere)."""
        out: List[Any] = [None] * self.n
        for w, conn in enumerate(self.conns):
            if not mine[w]:
                continue
            try:
                status, data = conn.recv()
            except EOFError:
                raise RuntimeError(f"host worker {w} (envs {self.slots[w]}) died"
                                   f"{' during ' + sent if sent else ' while starting'}") from None
            if status != "ok":
                raise RuntimeError(f"host worker {w} (envs {self.slots[w]}): {data}")
            for i, d in zip(mine[w], data or [None] * len(mine[w])):
                out[i] = d
        return out

    def reset(self) -> List[np.ndarray]:
        """Reset every env; a list of obs [num_envs_i, obs_dim]."""
        for conn in self.conns:
            conn.send(("reset", None))
        return self._gather("reset", self.slots)

    def step(self, actions: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """Step env i with actions[i] (all workers at once); a list of (next obs, transition, t)."""
        self.send(range(self.n), actions)
        return self.recv(range(self.n))

    def send(self, which: Sequence[int], actions: Sequence[np.ndarray]) -> None:
        """Send envs ``which[j]`` the actions ``actions[j]`` and return at once: their workers step
        them while the caller works; :meth:`recv` collects the results. Sends queue up in each
        worker, so the envs of a later send are stepped after those of an earlier one."""
        which, at = list(which), {i: j for j, i in enumerate(which)}
        mine = [[i for i in slots if i in at] for slots in self.slots]
        for w, conn in enumerate(self.conns):
            if mine[w]:
                conn.send(("step", ([self._local[i] for i in mine[w]], [np.asarray(actions[at[i]]) for i in mine[w]])))
        self._sent.append((which, mine))

    def recv(self, which: Sequence[int]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """The results of the oldest :meth:`send` (which must have been of envs ``which``): a list
        of (next obs, transition, t) in the order of ``which``."""
        sent, mine = self._sent.pop(0)
        if sent != list(which):
            raise RuntimeError(f"recv of envs {list(which)} before that of envs {sent}, sent first")
        out = self._gather("step", mine)
        return [out[i] for i in sent]

    def close(self) -> None:
        """Close the envs and stop the workers (a worker that does not stop in 10 s is killed)."""
        for conn in self.conns:
            try:
                conn.send(("close", None))
                conn.recv()
            except (EOFError, BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
        self.conns, self.procs = [], []


def balanced_pieces(sizes: Sequence[int], workers: int) -> List[Tuple[int, int, int, int]]:
    """Cut vector envs of ``sizes`` envs into pieces for ``workers`` processes, each worker
    stepping ``sum(sizes) / workers`` envs (rounded), as few pieces as that allows.

    Returns ``(group, start, stop, worker)`` per piece, in group order then env
    order: piece envs ``start..stop-1`` of group ``group``, stepped by ``worker``.
    The envs are laid end to end and worker w takes the w-th of ``workers``
    equal cuts, so a group is split only where a cut falls inside it.
    """
    total = int(sum(sizes))
    if workers < 1 or total < 1:
        raise ValueError(f"need workers >= 1 and envs >= 1, got {workers} and {total}")
    W, pieces, k = min(int(workers), total), [], 0
    for g, n in enumerate(sizes):
        start = 0
        while start < n:
            w = (k + start) * W // total
            stop = min(n, -(-(w + 1) * total // W) - k)  # where worker w's cut ends, within group g
            pieces.append((g, start, stop, w))
            start = stop
        k += n
    return pieces


def _concat(parts: Sequence[Any]) -> Any:
    """Pieces' arrays (or dicts of them, nested) joined along the env axis."""
    if len(parts) == 1:
        return parts[0]
    if isinstance(parts[0], dict):
        return {key: _concat([p[key] for p in parts]) for key in parts[0]}
    return np.concatenate([np.asarray(p) for p in parts])


class PiecedEnvs:
    """Groups (one vector env per run) made of pieces that may live in different workers.

    ``inner``: a :class:`WorkerEnvs` or :class:`LocalEnvs` over the pieces, in
    group order; ``owner[j]``: the group of piece j. Seen from outside it is one
    vector env per group, with the numbers of the unpieced env when a piece's
    envs keep their index in the group (``HostVecEnv(first=...)``).
    """

    def __init__(self, inner: Any, owner: Sequence[int]):
        self.inner, self.owner = inner, list(owner)
        if self.owner != sorted(self.owner):
            raise ValueError(f"pieces must come in group order, got owners {self.owner}")
        self.G = self.owner[-1] + 1
        self._of = [[j for j, g in enumerate(self.owner) if g == grp] for grp in range(self.G)]
        sizes = inner.num_envs
        self.num_envs = [sum(sizes[j] for j in js) for js in self._of]
        self._cuts = [np.cumsum([sizes[j] for j in js])[:-1] for js in self._of]

    def reset(self) -> List[np.ndarray]:
        """Reset every env; a list of obs [num_envs_g, obs_dim], one per group."""
        obs = self.inner.reset()
        return [_concat([obs[j] for j in js]) for js in self._of]

    def step(self, actions: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """Step group g with actions[g] (its pieces at once); a list of (next obs, transition, t)."""
        self.send(range(self.G), actions)
        return self.recv(range(self.G))

    def send(self, groups: Sequence[int], actions: Sequence[np.ndarray]) -> None:
        """Send groups ``groups[j]`` the actions ``actions[j]`` [num_envs_g, act_dim] (see
        :meth:`WorkerEnvs.send`)."""
        pieces = [j for g in groups for j in self._of[g]]
        split = [part for g, a in zip(groups, actions) for part in np.split(np.asarray(a), self._cuts[g])]
        self.inner.send(pieces, split)

    def recv(self, groups: Sequence[int]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """The results of the oldest :meth:`send`, of ``groups``: (next obs, transition, t) per group."""
        pieces = [j for g in groups for j in self._of[g]]
        outs = dict(zip(pieces, self.inner.recv(pieces)))
        return [tuple(_concat([outs[j][i] for j in self._of[g]]) for i in range(3)) for g in groups]

    def close(self) -> None:
        """Close the pieces (and their workers)."""
        self.inner.close()


def auto_workers(num_envs: int) -> int:
    """Workers to use by default for ``num_envs`` host envs in all: one per CPU (at most one per
    env), none on a single core."""
    cpus = os.cpu_count() or 1
    return 0 if cpus < 2 or num_envs < 2 else min(num_envs, cpus)
