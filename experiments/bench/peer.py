"""The ``peer`` section: Brax's own SAC trainer on the same env and sizes."""
from __future__ import annotations

import functools
from typing import Any, Callable, Dict, List, Optional

import jax
import jax.numpy as jnp

from experiments.bench.sizes import Sizes, dims
from experiments.bench.timing import rate_row


def install_device_put_replicated_shim() -> bool:
    """Give JAX back ``jax.device_put_replicated`` (removed upstream) for brax 0.14.2.

    Only when the attribute is missing; single device only (the peer runs
    with ``max_devices_per_host=1``). Returns whether the shim was installed.
    """
    if hasattr(jax, "device_put_replicated"):
        return False

    def device_put_replicated(x, devices):
        if len(devices) != 1:
            raise NotImplementedError("the bench's device_put_replicated shim supports one device")
        stacked = jax.tree_util.tree_map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
        return jax.device_put(stacked, devices[0])

    jax.device_put_replicated = device_put_replicated
    return True


def peer_settings(sz: Sizes, repeats: int) -> Dict[str, Any]:
    """Keyword arguments of ``brax.training.agents.sac.train`` (minus env and callbacks)."""
    epochs = max(sz.peer_epochs, repeats + 1)
    steps = sz.peer_prefill + epochs * sz.peer_steps_per_epoch * sz.peer_envs
    return dict(num_timesteps=steps, episode_length=1000, num_envs=sz.peer_envs,
                num_eval_envs=sz.peer_envs, learning_rate=3e-4, discounting=0.99, seed=0,
                batch_size=sz.batch, num_evals=epochs + 1, normalize_observations=False,
                max_devices_per_host=1, tau=0.005, min_replay_size=sz.peer_prefill,
                max_replay_size=sz.buffer, grad_updates_per_step=sz.peer_envs, deterministic_eval=True)


def bench_peer(sz: Sizes, repeats: int, after_epoch: Optional[Callable[[], None]] = None) -> Dict[str, Any]:
    """The ``peer`` row: Brax SAC's env-steps/s (its per-epoch ``training/sps``).

    The first training epoch compiles and is dropped; the others are the
    timed repeats. Brax's sps excludes its evaluations and the prefill.
    ``after_epoch()``, if given, runs after each training epoch and its
    evaluation (from Brax's progress callback, outside its timing), the
    compiling epoch's included.
    """
    from brax import envs as brax_envs
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    from foda_jax.envs.adapters import patch_clip_kwargs

    shim = install_device_put_replicated_shim()
    env = brax_envs.get_environment(sz.peer_env, backend="mjx")
    patch_clip_kwargs()
    kw = peer_settings(sz, repeats)
    sps: List[float] = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            if after_epoch is not None:
                after_epoch()

    factory = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=tuple(sz.e2e_hidden))
    brax_sac.train(environment=env, network_factory=factory, progress_fn=progress, **kw)
    per_epoch = sz.peer_steps_per_epoch * sz.peer_envs
    times = [per_epoch / s for s in sps[1:]]
    settings = dict(trainer="brax.training.agents.sac.train", env=sz.peer_env, backend="mjx",
                    hidden=dims(sz.e2e_hidden), env_steps_per_epoch=per_epoch, epochs_timed=len(times),
                    device_put_replicated_shim=shim, **kw)
    row = rate_row("peer", f"brax-sac {sz.peer_env} n={sz.peer_envs} ups=1", settings, per_epoch,
                   "env-steps/s", per_epoch / sps[0], times, None)
    row["cache_size"] = None
    return row
