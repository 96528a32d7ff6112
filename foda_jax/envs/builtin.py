"""Pure-JAX tasks cheap enough for CPU tests and the default ``make train``.

* ``pendulum``: continuous pendulum swing-up (the classic Pendulum-v1
  dynamics): obs [cos th, sin th, th_dot], torque = 2 * action, reward
  -(th^2 + 0.1 th_dot^2 + 0.001 torque^2), never terminates, 200-step limit.
* ``pointmass``: a 2-D point that must reach the origin; reward -|x| per step,
  +10 and a true termination inside radius 0.1, 100-step limit. It exists to
  exercise termination vs truncation.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from foda_jax.envs.base import EnvSpec

_MAX_SPEED, _MAX_TORQUE, _DT, _G, _M, _L = 8.0, 2.0, 0.05, 10.0, 1.0, 1.0


def _angle_normalize(x):
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


def _pendulum_obs(q):
    th, thdot = q[0], q[1]
    return jnp.stack([jnp.cos(th), jnp.sin(th), thdot]).astype(jnp.float32)


def _pendulum_reset(key):
    q = jax.random.uniform(key, (2,), jnp.float32, jnp.array([-jnp.pi, -1.0]), jnp.array([jnp.pi, 1.0]))
    return q, _pendulum_obs(q)


def _pendulum_step(q, action):
    th, thdot = q[0], q[1]
    u = _MAX_TORQUE * jnp.clip(action[0], -1.0, 1.0)
    cost = _angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
    thdot = thdot + (3 * _G / (2 * _L) * jnp.sin(th) + 3.0 / (_M * _L**2) * u) * _DT
    thdot = jnp.clip(thdot, -_MAX_SPEED, _MAX_SPEED)
    q = jnp.stack([th + thdot * _DT, thdot]).astype(jnp.float32)
    return q, _pendulum_obs(q), (-cost).astype(jnp.float32), jnp.zeros((), jnp.bool_)


def pendulum() -> EnvSpec:
    """Continuous pendulum swing-up; optimal returns are about -150 per episode."""
    return EnvSpec("pendulum", 3, 1, 200, _pendulum_reset, _pendulum_step)


def _point_reset(key):
    x = jax.random.uniform(key, (2,), jnp.float32, -1.0, 1.0)
    return x, x


def _point_step(x, action):
    x = jnp.clip(x + 0.1 * jnp.clip(action, -1.0, 1.0), -2.0, 2.0)
    dist = jnp.linalg.norm(x)
    terminated = dist < 0.1
    reward = jnp.where(terminated, 10.0, -dist).astype(jnp.float32)
    return x, x, reward, terminated


def pointmass() -> EnvSpec:
    """2-D point reaching the origin, with true terminations."""
    return EnvSpec("pointmass", 2, 2, 100, _point_reset, _point_step)


BUILTIN = {"pendulum": pendulum, "pointmass": pointmass}
