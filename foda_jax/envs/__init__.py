"""Environments: one functional interface, one shared wrapper, a name registry."""
from foda_jax.envs.base import EnvSpec
from foda_jax.envs.registry import make, valid_names
from foda_jax.envs.wrapper import EnvState, Transition, batch_reset, batch_step

__all__ = ["EnvSpec", "EnvState", "Transition", "make", "valid_names", "batch_reset", "batch_step"]
