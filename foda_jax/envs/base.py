"""The functional environment interface every family adapts to.

A family adapter is an :class:`EnvSpec`: pure ``reset``/``step`` functions
over a family-specific inner state, for ONE environment (the caller vmaps).
Adapters report *termination* only; time limits (truncation), auto-reset and
the episode bookkeeping FoDA needs (t, C_t, s0) live in one shared wrapper,
:mod:`foda_jax.envs.wrapper`, so every family behaves the same.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Tuple

import jax

Array = jax.Array
InnerState = Any

# reset(key) -> (inner_state, obs[obs_dim])
ResetFn = Callable[[Array], Tuple[InnerState, Array]]
# step(inner_state, action[act_dim]) -> (inner_state, obs, reward[], terminated[])
StepFn = Callable[[InnerState, Array], Tuple[InnerState, Array, Array, Array]]


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """A single (unbatched) environment as pure functions.

    Attributes:
      name: registry name, e.g. ``"pendulum"`` or ``"cheetah-run"``.
      obs_dim: length of the flat float32 observation vector.
      act_dim: length of the action vector; actions live in [-1, 1]^act_dim.
      episode_length: time limit; the wrapper truncates after this many steps.
      reset: ``key -> (inner, obs)``; must be jittable and vmappable.
      step: ``(inner, action) -> (inner, obs, reward, terminated)``; reward and
        terminated are scalars (float32 / bool). ``terminated`` means a true
        terminal state (no bootstrap), never a time limit.
      family: ``"builtin"``, ``"brax"``, ``"playground"`` (jittable) or
        ``"host"`` (stepped on the host, e.g. MetaWorld).
    """

    name: str
    obs_dim: int
    act_dim: int
    episode_length: int
    reset: ResetFn
    step: StepFn
    family: str = "builtin"
