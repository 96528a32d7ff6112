"""Shard the run axis over devices and hosts (docs/scaling.md).

The programs (:mod:`foda_jax.runner.programs`) are ``jax.vmap`` over a run axis R (seeds x methods x
swept Hyper points). Runs never talk to each other, so the run axis is
embarrassingly parallel: here it is split over a 1-D device mesh whose only
axis is named ``"runs"``. Every leaf of every input and output (keys,
Hyper, the TrainState, the chunk metrics, the eval returns) carries R as its
leading axis and gets ``NamedSharding(mesh, P("runs"))``; each device holds
R/D whole runs and runs the same per-run code as on one device, with no
cross-device collective in the compiled program.

* :func:`run_mesh` / :func:`shard_runs` / :func:`unshard`: the mesh, placing a
  run-stacked pytree on it, and gathering it back to host numpy (what a
  checkpoint stores, so it restores onto any device count).
* :func:`sharded_jit`: ``jax.jit`` of a run-vmapped function with every
  input and output split over the run axis (what ``Programs`` uses on a mesh).
* Several hosts, one process each: :func:`host_index_count` (from
  ``JAX_PROCESS_ID``/``JAX_NUM_PROCESSES``, or ``jax.distributed`` if the
  caller initialised it), :func:`host_slice`,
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
from typing import Any, Callable, Mapping, Optional, Sequence, Tuple, Union

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "runs"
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
    first call of a mesh-placed ``Programs`` function) places it again.
    """
    return jax.device_get(tree)


# --- the programs --------------------------------------------------------------
class ShardedFunction:
    """A run-vmapped function jitted with every input and output split over the run axis.

    ``jitted`` is ``jax.jit(fn, in_shardings=P("runs"), out_shardings=P("runs"))``
    on ``mesh``; calling the object first moves the arguments there
    (:func:`shard_runs`; a no-op for arguments already placed).
    """

    def __init__(self, fn: Callable, mesh: Mesh, donate_argnums: Union[int, Sequence[int]] = (),
                 compiler_options: Optional[dict] = None):
        self.mesh = mesh
        s = run_sharding(mesh)
        self.jitted = jax.jit(fn, in_shardings=s, out_shardings=s, donate_argnums=donate_argnums,
                              compiler_options=compiler_options)

    def __call__(self, *args):
        return self.jitted(*shard_runs(args, self.mesh))

    def lower(self, *args):
        """``jax.jit(...).lower`` on the sharded arguments (HLO inspection, compiling ahead);
        ``jax.ShapeDtypeStruct`` leaves are lowered as if placed on the mesh (nothing is moved)."""
        if any(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(args)):
            s = run_sharding(self.mesh)
            return self.jitted.lower(*jax.tree_util.tree_map(
                lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s, weak_type=x.weak_type), args))
        return self.jitted.lower(*shard_runs(args, self.mesh))


def sharded_jit(fn: Callable, mesh: Mesh, donate_argnums: Union[int, Sequence[int]] = (),
                compiler_options: Optional[dict] = None) -> ShardedFunction:
    """``jax.jit`` of a run-vmapped ``fn`` whose arguments and results all lead with the run axis,
    split over ``mesh`` (``compiler_options``: XLA options, as ``jax.jit``'s)."""
    return ShardedFunction(fn, mesh, donate_argnums, compiler_options)


# --- several hosts ---------------------------------------------------------------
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


def host_spec(run_spec, sl: Optional[HostSlice] = None):
    """The RunSpec of this host's runs: labels, Hyper points and keys of ``host_slice``.

    Each run keeps its own key and Hyper, so its result does not depend on
    how many hosts or devices there are. One process: ``run_spec`` itself.
    """
    sl = host_slice(run_spec.num_runs) if sl is None else sl
    if sl.count == 1:
        return run_spec
    take = lambda x: x[sl.start:sl.stop]  # noqa: E731
    return dataclasses.replace(run_spec, labels=list(run_spec.labels[sl.start:sl.stop]),
                               hypers=jax.tree_util.tree_map(take, run_spec.hypers), keys=take(run_spec.keys))


def host_run_dir(run_dir: str, sl: Optional[HostSlice] = None) -> str:
    """Where this host writes logs and checkpoints: ``run_dir`` (one process) or ``run_dir/hostI-of-H``.

    ``sl`` defaults to this process's index and count (:func:`host_index_count`).
    """
    index, count = host_index_count() if sl is None else (sl.index, sl.count)
    return run_dir if count == 1 else os.path.join(run_dir, f"host{index}-of-{count}")


