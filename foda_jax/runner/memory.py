"""Refuse replay buffers that cannot fit the device, before anything is allocated.

On a GPU the buffers are compared with the device's allocator limit. On the
CPU the state lives in host memory and a checkpoint save makes a host copy
of it, so twice the buffers are compared with the least of: physical RAM,
what the address-space limit (``ulimit -v``) leaves this process, and what
the cgroup memory limit (containers, batch jobs) leaves.
"""
from __future__ import annotations

import resource
from typing import Optional, Tuple

from foda_jax import replay
from foda_jax.config import Config, ConfigError
from foda_jax.envs.base import EnvSpec
from foda_jax.envs.wrapper import example_transition
from foda_jax.runner.rundir import runinfo

CGROUP_FILES = ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes")
CGROUP_USED = ("/sys/fs/cgroup/memory.current", "/sys/fs/cgroup/memory/memory.usage_in_bytes")


def check_memory(cfg: Config, num_runs: int, env_spec: EnvSpec, grouped: bool = False) -> int:
    """The bytes ``num_runs`` replay buffers need on one device; ConfigError if they cannot fit.

    ``replay.nbytes`` of one run's buffer (``cfg.buffer_size`` transitions of
    ``env_spec``) times ``num_runs``, times 2 on the CPU (the state and a
    save's host copy) or with run groups (``grouped``: a chunk holds the
    groups' slices of the state beside it), against :func:`available`.
    """
    import jax

    per_run = replay.nbytes(example_transition(env_spec), cfg.buffer_size, "logratio" in cfg.active_learners)
    cpu = jax.default_backend() == "cpu"
    need = per_run * num_runs * (2 if cpu or grouped else 1)
    have, where = available(cpu)
    if have is not None and need > have:
        hb = runinfo.human_bytes
        twice = (" x 2 (the state and a checkpoint's host copy)" if cpu else
                 " x 2 (the state and its run groups' copy)" if grouped else "")
        raise ConfigError(f"replay buffers need {hb(need)} ({num_runs} run(s) x {cfg.buffer_size} slots x "
                          f"{per_run // cfg.buffer_size} B{twice}) but {where} has {hb(have)}; "
                          f"lower --buffer-size or the number of runs")
    return need


def available(cpu: bool) -> Tuple[Optional[int], str]:
    """(bytes, where) the replay buffers may use: the device's limit, on the CPU the least host limit."""
    have, where = runinfo.device_memory_bytes()
    if not cpu:
        return have, where
    for limit, name in (address_space_left(), "the address-space limit (ulimit -v)"), \
                       (cgroup_left(), "the cgroup memory limit"):
        if limit is not None and (have is None or limit < have):
            have, where = limit, name
    return have, where


def address_space_left() -> Optional[int]:
    """Bytes the address-space limit (RLIMIT_AS) leaves above this process's mapped size, None if unlimited."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    return max(0, soft - _status_kb("VmSize") * 1024)


def cgroup_left() -> Optional[int]:
    """Bytes the cgroup memory limit leaves above the cgroup's current use, None if none is set."""
    limit, used = _first_int(CGROUP_FILES), _first_int(CGROUP_USED)
    if limit is None or limit >= 1 << 60:  # 'max', or cgroup v1's "no limit"
        return None
    return max(0, limit - (used or 0))


def _status_kb(field: str) -> int:
    """A ``kB`` field of ``/proc/self/status`` (0 where unknown)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _first_int(paths) -> Optional[int]:
    """The integer in the first readable file of ``paths`` (None if none holds one)."""
    for p in paths:
        try:
            with open(p) as f:
                return int(f.read().strip())
        except (OSError, ValueError):
            continue
    return None
