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
  step at the same time.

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

    def reset(self) -> List[np.ndarray]:
        """Reset every env; a list of obs [num_envs_i, obs_dim]."""
        return [np.asarray(e.reset()) for e in self.envs]

    def step(self, actions: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """Step env i with actions[i]; a list of (next obs, transition dict, t after the step)."""
        out = []
        for e, a in zip(self.envs, actions):
            obs, tr = e.step(a)
            out.append((obs, tr, np.asarray(e.t, np.int32)))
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
            conn.send(("ok", group.reset() if cmd == "reset" else group.step(data)))
    except EOFError:  # the parent went away
        return
    except Exception as e:  # noqa: BLE001 - sent back to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))


class WorkerEnvs:
    """Host vector envs built from recipes and stepped in ``workers`` processes.

    Env i lives in worker ``i % workers``; the lists in and out keep the
    envs' order, as :class:`LocalEnvs` does.
    """

    def __init__(self, recipes: Sequence[Recipe], workers: int):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        ctx = mp.get_context("spawn")
        self.n, self.W = len(recipes), min(int(workers), len(recipes))
        self.slots = [list(range(w, self.n, self.W)) for w in range(self.W)]
        self.conns, self.procs = [], []
        for w in range(self.W):
            parent, child = ctx.Pipe()
            p = ctx.Process(target=_serve, args=(child, [recipes[i] for i in self.slots[w]]), daemon=True)
            p.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(p)
        sizes = self._gather(None)  # waits for every worker to build its envs
        self.num_envs = [sizes[i] for i in range(self.n)]

    def _gather(self, sent: Optional[str]) -> List[Any]:
        """Each worker's reply, spread back into env order."""
        out: List[Any] = [None] * self.n
        for w, conn in enumerate(self.conns):
            try:
                status, data = conn.recv()
            except EOFError:
                raise RuntimeError(f"host worker {w} (envs {self.slots[w]}) died"
                                   f"{' during ' + sent if sent else ' while starting'}") from None
            if status != "ok":
                raise RuntimeError(f"host worker {w} (envs {self.slots[w]}): {data}")
            for i, d in zip(self.slots[w], data or [None] * len(self.slots[w])):
                out[i] = d
        return out

    def reset(self) -> List[np.ndarray]:
        """Reset every env; a list of obs [num_envs_i, obs_dim]."""
        for conn in self.conns:
            conn.send(("reset", None))
        return self._gather("reset")

    def step(self, actions: Sequence[np.ndarray]) -> List[Tuple[np.ndarray, dict, np.ndarray]]:
        """Step env i with actions[i] (all workers at once); a list of (next obs, transition, t)."""
        for w, conn in enumerate(self.conns):
            conn.send(("step", [np.asarray(actions[i]) for i in self.slots[w]]))
        return self._gather("step")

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


def auto_workers(num_groups: int) -> int:
    """Workers to use by default: one per env group up to the CPU count, none on a single core."""
    cpus = os.cpu_count() or 1
    return 0 if cpus < 2 or num_groups < 2 else min(num_groups, cpus)
