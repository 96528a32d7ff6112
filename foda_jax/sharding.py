"""Shard the run axis over devices and hosts (docs/scaling.md).

The driver's programs are ``jax.vmap`` over a run axis R (seeds x methods x
swept Hyper points). Runs never talk to each other, so the run axis is
embarrassingly parallel: here it is split over a 1-D device mesh whose only
axis is named ``"runs"``. Every leaf of every input and output (keys,
Hyper, the TrainState, the chunk metrics, the eval returns) carries R as its
leading axis and gets ``NamedSharding(mesh, P("runs"))``; each device holds
R/D whole runs and runs the same per-run code as on one device, with no
cross-device collective in the compiled program (:func:`collectives`).

* :func:`run_mesh` / :func:`shard_runs` / :func:`unshard`: the mesh, placing a
  run-stacked pytree on it, and gathering it back to host numpy (what a
  checkpoint stores, so it restores onto any device count).
* :class:`ShardedPrograms`: a drop-in for ``driver.Programs``;
  :func:`sharded_jit` for any other run-vmapped function (the host loop's).
* Several hosts, one process each: :func:`host_index_count` (from
  ``JAX_PROCESS_ID``/``JAX_NUM_PROCESSES``, or ``jax.distributed`` once
  :func:`maybe_initialize_distributed` started it), :func:`host_slice`,
  :func:`host_spec` and :func:`host_run_dir`: each host takes a contiguous
  slice of the runs, shards it over its own devices and writes its own logs
  and checkpoints. No computation spans hosts.

Divisibility: R must be a multiple of the number of devices used. An
explicit device count that does not divide R is refused with a one-line
ValueError (runs are not padded); ``devices="all"`` uses the largest number
of local devices that divides R (see :func:`resolve_devices`).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple, Union

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from foda_jax.driver import Programs

AXIS = "runs"
# Cross-device HLO ops; a run-sharded program must contain none of them.
COLLECTIVE_OPS = ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "ragged-all-to-all",
                  "collective-permute", "collective-broadcast")
_COLLECTIVE_RE = re.compile(r"\b(" + "|".join(re.escape(op) for op in COLLECTIVE_OPS) + r")(-start)?\(")
Devices = Union[None, int, str, Sequence[Any]]


class DevicesError(ValueError, argparse.ArgumentTypeError):
    """A bad ``--devices`` value (a ValueError; argparse prints its message as is)."""


# --- devices and the mesh ----------------------------------------------------
def parse_devices(text: Union[str, int, None]) -> Optional[int]:
    """The ``--devices`` flag: ``"all"`` (or None) -> None, ``"N"`` -> N >= 1; else ValueError.

    Usable as an argparse ``type=`` (DevicesError is both a ValueError and an
    ArgumentTypeError); None means "all local devices".
    """
    if text is None or (isinstance(text, str) and text.strip().lower() == "all"):
        return None
    try:
        n = int(text)
    except (TypeError, ValueError):
        raise DevicesError(f"--devices must be 'all' or a positive integer, got {text!r}") from None
    if n < 1:
        raise DevicesError(f"--devices must be 'all' or a positive integer, got {text!r}")
    return n


def local_devices(num_devices: Optional[int] = None) -> list:
    """The first ``num_devices`` of this process's devices (all if None); ValueError if too many."""
    devs = jax.local_devices()
    if num_devices is None:
        return list(devs)
    n = parse_devices(num_devices)
    if n > len(devs):
        raise ValueError(f"--devices {n} asks for more devices than this host has ({len(devs)} "
                         f"{devs[0].platform} device(s))")
    return list(devs[:n])


def run_mesh(num_devices: Devices = None) -> Mesh:
    """A 1-D Mesh with axis ``"runs"`` over the first ``num_devices`` local devices.

    ``num_devices``: None / ``"all"`` (every local device), an int, or an
    explicit sequence of devices.
    """
    if num_devices is None or isinstance(num_devices, (int, str)):
        devs = local_devices(parse_devices(num_devices))
    else:
        devs = list(num_devices)
    kw = {}
    axis_type = getattr(jax.sharding, "AxisType", None)
    if axis_type is not None:  # pin Auto: the vmapped code carries no sharding annotations
        kw["axis_types"] = (axis_type.Auto,)
    return Mesh(np.asarray(devs, dtype=object), (AXIS,), **kw)


def run_sharding(mesh: Mesh) -> NamedSharding:
    """``NamedSharding(mesh, P("runs"))``: leading (run) axis split, other axes whole."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def divisibility_error(num_runs: int, num_devices: int) -> ValueError:
    """The one-line ValueError for R runs that do not split evenly over D devices."""
    divisors = [d for d in range(1, num_runs + 1) if num_runs % d == 0]
    return ValueError(f"{num_runs} runs do not divide over {num_devices} devices; use --devices with a "
                      f"divisor of {num_runs} ({', '.join(map(str, divisors))}) or change the number of "
                      f"runs (seeds x grid points) to a multiple of {num_devices}")


def resolve_devices(devices: Devices, num_runs: int) -> list:
    """The devices R=``num_runs`` runs are sharded over, for a ``--devices`` value.

    An int N (or a string "N"): the first N local devices, and R must be a
    multiple of N (else :func:`divisibility_error`). None / ``"all"``: the
    largest number of local devices that divides R (all of them when it
    does; 1 for a single run) -- compare ``len(result)`` to
    ``jax.local_device_count()`` to tell the user.
    """
    if devices is not None and not isinstance(devices, (int, str)):
        devs = list(devices)
    elif parse_devices(devices) is None:
        devs = local_devices()
        n = max(d for d in range(1, len(devs) + 1) if num_runs % d == 0)
        return devs[:n]
    else:
        devs = local_devices(parse_devices(devices))
    if num_runs % len(devs):
        raise divisibility_error(num_runs, len(devs))
    return devs


# --- placing and gathering run-stacked trees ----------------------------------
def shard_runs(tree, mesh: Mesh):
    """Put every leaf of a run-stacked pytree on ``mesh``, split along its leading (run) axis.

    A leaf already so placed is not copied. Raises a one-line ValueError if a
    leaf has no leading axis or its length does not divide over the mesh.
    """
    sharding, d = run_sharding(mesh), mesh.devices.size
    for x in jax.tree_util.tree_leaves(tree):
        shape = np.shape(x)
        if not shape:
            raise ValueError("shard_runs: every leaf needs a leading run axis; got a scalar")
        if shape[0] % d:
            raise divisibility_error(shape[0], d)
    return jax.device_put(tree, sharding)


def unshard(tree):
    """A host (numpy) copy of a sharded pytree: every run gathered from its device.

    This is what checkpoints store (``jax.device_get``), so a state saved
    from D devices restores onto any device count: ``shard_runs`` (or the
    first call of a :class:`ShardedPrograms` function) places it again.
    """
    return jax.device_get(tree)


def collectives(compiled_text: str) -> Dict[str, int]:
    """Count of every cross-device collective op in an HLO text (empty: runs stay independent).

    Pass ``jitted.lower(*args).compile().as_text()``.
    """
    out: Dict[str, int] = {}
    for m in _COLLECTIVE_RE.finditer(compiled_text):
        out[m.group(1)] = out.get(m.group(1), 0) + 1
    return out


# --- the programs --------------------------------------------------------------
class ShardedFunction:
    """A run-vmapped function jitted with every input and output split over the run axis.

    ``jitted`` is ``jax.jit(fn, in_shardings=P("runs"), out_shardings=P("runs"))``
    on ``mesh``; calling the object first moves the arguments there
    (:func:`shard_runs`; a no-op for arguments already placed).
    """

    def __init__(self, fn: Callable, mesh: Mesh, donate_argnums: Union[int, Sequence[int]] = ()):
        self.mesh = mesh
        s = run_sharding(mesh)
        self.jitted = jax.jit(fn, in_shardings=s, out_shardings=s, donate_argnums=donate_argnums)

    def __call__(self, *args):
        return self.jitted(*shard_runs(args, self.mesh))

    def lower(self, *args):
        """``jax.jit(...).lower`` on the sharded arguments (for HLO inspection)."""
        return self.jitted.lower(*shard_runs(args, self.mesh))


def sharded_jit(fn: Callable, mesh: Mesh, donate_argnums: Union[int, Sequence[int]] = ()) -> ShardedFunction:
    """``jax.jit`` of a run-vmapped ``fn`` whose arguments and results all lead with the run axis,
    split over ``mesh`` (e.g. the host loop's programs)."""
    return ShardedFunction(fn, mesh, donate_argnums)


class ShardedPrograms(Programs):
    """``driver.Programs`` with the run axis split over ``devices`` (same attributes and calls).

    ``devices``: None / ``"all"``, an int, or a sequence of devices (see
    :func:`resolve_devices`; with ``num_runs`` given, "all" picks the largest
    dividing count and an explicit count is checked now, otherwise at the
    first call). ``init(keys, hypers)``, ``chunk(state)``,
    ``chunk_of(n, phase)(state)`` and ``evaluate(params, keys)`` accept run-stacked
    trees on any device (host numpy, one device, another mesh), move them
    onto this mesh, and return trees sharded over it.
    """

    def __init__(self, ag, chunk_iters: int, eval_episodes: int, devices: Devices = None,
                 num_runs: Optional[int] = None):
        from foda_jax import train as T

        self.mesh = run_mesh(devices if num_runs is None else resolve_devices(devices, num_runs))
        self.ag, self.chunk_iters = ag, chunk_iters
        self.num_devices = self.mesh.devices.size
        self.sharding = run_sharding(self.mesh)
        self.init = sharded_jit(jax.vmap(lambda k, h: T.init_state(ag, k, h)), self.mesh)
        self._chunks = {}
        self.chunk = self.chunk_of(chunk_iters)
        self.evaluate = sharded_jit(jax.vmap(T.make_eval(ag, eval_episodes)), self.mesh)

    def _make_chunk(self, n: int, phase: str) -> ShardedFunction:
        from foda_jax import train as T

        # Each device vmaps over its own runs inside a shard_map, so the chunk's
        # "did any episode end" psum (train.RUN_AXIS) stays on the device: no
        # collective, and resets are computed only when a local run needs one.
        local = jax.vmap(T.make_chunk(self.ag, n, T.RUN_AXIS, phase), axis_name=T.RUN_AXIS)
        spec = PartitionSpec(AXIS)
        return sharded_jit(jax.shard_map(local, mesh=self.mesh, in_specs=(spec,), out_specs=spec, check_vma=False),
                           self.mesh, donate_argnums=0)

    def describe(self) -> str:
        """One line for the run's banner, e.g. ``sharded over 4 gpu device(s) of 8``."""
        kind = self.mesh.devices.flat[0].platform
        return f"sharded over {self.num_devices} {kind} device(s) of {jax.local_device_count()}"


# --- several hosts ---------------------------------------------------------------
DISTRIBUTED_ENV = "FODA_JAX_DISTRIBUTED"  # "1"/"auto": initialise from cluster auto-detection


def maybe_initialize_distributed(enable: Optional[bool] = None,
                                 env: Optional[Mapping[str, str]] = None) -> bool:
    """Call ``jax.distributed.initialize()`` when this is one process of a multi-host launch.

    It is, when ``enable`` is True, or (``enable`` None) when the environment
    sets ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0; then
    ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` are read too, or left to
    cluster auto-detection) or ``FODA_JAX_DISTRIBUTED=1`` (SLURM / Open MPI /
    Kubernetes auto-detection fills in everything). Must run before any
    other JAX call. Returns whether JAX is now distributed (a no-op if it
    already was). Raises ValueError (one line) for a bad value.

    Training needs no cross-host communication, and orbax (0.12) in a
    multi-process JAX writes host (numpy) leaves from process 0 only and
    refuses host-local device arrays, so per-host checkpoints do not work
    here: the CLI runs hosts as independent processes instead (only
    ``JAX_PROCESS_ID``/``JAX_NUM_PROCESSES``, see :func:`host_index_count`).
    """
    env = os.environ if env is None else env
    if enable is None:
        enable = bool(env.get("JAX_COORDINATOR_ADDRESS")) or \
            env.get(DISTRIBUTED_ENV, "").lower() in ("1", "true", "auto")
    if not enable:
        return False
    if jax.distributed.is_initialized():
        return True
    kw = {}
    for name, key in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        if env.get(key):
            try:
                kw[name] = int(env[key])
            except ValueError:
                raise ValueError(f"{key} must be an integer, got {env[key]!r}") from None
    if env.get("JAX_COORDINATOR_ADDRESS"):
        kw["coordinator_address"] = env["JAX_COORDINATOR_ADDRESS"]
    jax.distributed.initialize(**kw)
    return True


def host_index_count(env: Optional[Mapping[str, str]] = None) -> Tuple[int, int]:
    """(index, count) of this process among the hosts of a launch.

    With ``jax.distributed`` initialised: ``jax.process_index()`` and
    ``jax.process_count()``. Otherwise (independent processes, the CLI's
    way): ``JAX_PROCESS_ID`` and ``JAX_NUM_PROCESSES`` from the environment,
    default 0 and 1. ValueError (one line) for bad values.
    """
    if jax.distributed.is_initialized():
        return jax.process_index(), jax.process_count()
    env = os.environ if env is None else env
    vals = []
    for key, default in (("JAX_PROCESS_ID", 0), ("JAX_NUM_PROCESSES", 1)):
        try:
            vals.append(int(env.get(key) or default))
        except ValueError:
            raise ValueError(f"{key} must be an integer, got {env[key]!r}") from None
    index, count = vals
    if count < 1 or not 0 <= index < count:
        raise ValueError(f"JAX_PROCESS_ID {index} must be in [0, JAX_NUM_PROCESSES={count})")
    return index, count


@dataclasses.dataclass(frozen=True)
class HostSlice:
    """The contiguous run indices ``[start, stop)`` that process ``index`` of ``count`` owns."""

    start: int
    stop: int
    index: int
    count: int

    @property
    def suffix(self) -> str:
        """Per-host run-dir component: ``""`` for one process, else e.g. ``"host1-of-4"``."""
        return "" if self.count == 1 else f"host{self.index}-of-{self.count}"

    def describe(self) -> str:
        """One line naming the host and its runs, e.g. ``host 1 of 4: runs 8..15``."""
        return f"host {self.index} of {self.count}: runs {self.start}..{self.stop - 1}"

    def __len__(self) -> int:
        return self.stop - self.start


def host_slice(num_runs: int, index: Optional[int] = None, count: Optional[int] = None) -> HostSlice:
    """This host's slice of R runs: R/H contiguous runs for process ``index`` of ``count``.

    Defaults to :func:`host_index_count`. R must be a multiple of the number
    of processes (one-line ValueError otherwise).
    """
    if index is None or count is None:
        index, count = host_index_count()
    if not 0 <= index < count:
        raise ValueError(f"process index {index} is not in [0, {count})")
    if num_runs % count:
        raise ValueError(f"{num_runs} runs do not divide over {count} hosts; make the number of runs "
                         f"(seeds x grid points) a multiple of {count}")
    per = num_runs // count
    return HostSlice(index * per, (index + 1) * per, index, count)


def host_spec(spec, sl: Optional[HostSlice] = None):
    """The RunSpec of this host's runs: labels, Hyper points and keys of ``host_slice``.

    Each run keeps its own key and Hyper, so its result does not depend on
    how many hosts or devices there are. One process: ``spec`` itself.
    """
    sl = host_slice(spec.num_runs) if sl is None else sl
    if sl.count == 1:
        return spec
    take = lambda x: x[sl.start:sl.stop]  # noqa: E731
    return dataclasses.replace(spec, labels=list(spec.labels[sl.start:sl.stop]),
                               hypers=jax.tree_util.tree_map(take, spec.hypers), keys=take(spec.keys))


def host_run_dir(run_dir: str, sl: Optional[HostSlice] = None) -> str:
    """Where this host writes logs and checkpoints: ``run_dir`` (one process) or ``run_dir/hostI-of-H``.

    ``sl`` defaults to this process's index and count (:func:`host_index_count`).
    """
    index, count = host_index_count() if sl is None else (sl.index, sl.count)
    return run_dir if count == 1 else os.path.join(run_dir, f"host{index}-of-{count}")


