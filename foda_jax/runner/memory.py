"""Refuse replay buffers that cannot fit the device, before anything is allocated."""
from __future__ import annotations

from foda_jax import replay
from foda_jax.config import Config, ConfigError
from foda_jax.envs.base import EnvSpec
from foda_jax.envs.wrapper import example_transition
from foda_jax.runner import runinfo


def check_memory(cfg: Config, num_runs: int, env_spec: EnvSpec) -> int:
    """The bytes of ``num_runs`` replay buffers on one device; ConfigError if they exceed its memory.

    ``replay.nbytes`` of one run's buffer (``cfg.buffer_size`` transitions of
    ``env_spec``) times ``num_runs``, against
    :func:`foda_jax.runner.runinfo.device_memory_bytes`.
    """
    per_run = replay.nbytes(example_transition(env_spec), cfg.buffer_size)
    need = per_run * num_runs
    have, where = runinfo.device_memory_bytes()
    if have is not None and need > have:
        hb = runinfo.human_bytes
        raise ConfigError(f"replay buffers need {hb(need)} ({num_runs} run(s) x {cfg.buffer_size} slots x "
                          f"{per_run // cfg.buffer_size} B) but {where} has {hb(have)}; "
                          f"lower --buffer-size or the number of runs")
    return need
