"""Configuration: a frozen static ``Config`` and a traced ``Hyper`` pytree.

Static fields fix shapes and code paths (one compile per value); ``Hyper``
holds scalars that may differ between runs of ONE compiled program, so a
sweep over them (eta0, T, or the method coefficients) is a ``jax.vmap``.

A method is a point in ``Hyper``: the critic weight is

    w = omega^{omega_on} * f_foda(inv_eta0) * f_lr^{lr_on} * tau^{remert_on} * e^{remern_on}

with ``inv_eta0 = 1/eta0`` (0 switches FoDA off, i.e. eta0 = inf) and
``f_lr = max(0, 1 + L)`` foda-lr's prefix log-ratio factor. FoDA's
``Delta = delta_c * C_t + delta_v * ((1 - term) V(s') - V(s0))``: both 1 for
foda; foda-c (delta_v = 0) and foda-v (delta_c = 0) are its two ablations.
Methods that differ only in these coefficients share one program (``experiments``).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Tuple

import jax.numpy as jnp
import numpy as np
from flax import struct

from foda_jax.errors import ConfigError  # noqa: F401  (raised here; imported from here too)
from foda_jax.layout import TRAIN_METRICS  # noqa: F401  (Layout.train_metrics; imported from here too)

METHODS = ("sac", "lfiw", "foda", "foda-c", "foda-v", "foda-lr", "remert", "remern", "per")
# FoDA and its two ablations of Delta: the methods whose weight uses eta0
FODA_METHODS = ("foda", "foda-c", "foda-v")
FODA_NORMS = ("paper", "code")
MATMUL_DTYPES = ("float32", "bfloat16")
# Which auxiliary learners each method needs (static: decides what is built).
LEARNERS = {
    "sac": frozenset(),
    "lfiw": frozenset({"disc"}),
    "foda": frozenset({"disc", "value"}),
    "foda-c": frozenset({"disc", "value"}),  # the value net trains, unused by Delta: the same program as foda
    "foda-v": frozenset({"disc", "value"}),
    "foda-lr": frozenset({"disc", "logratio"}),  # logratio: the buffer's L and the actor snapshot
    "remert": frozenset({"disc", "remert"}),
    "remern": frozenset({"disc", "errnet"}),
    "per": frozenset({"per"}),
}


@dataclasses.dataclass(frozen=True)
class Config:
    """Static configuration of a run (hashable; never mutated).

    Sizes: ``buffer_size`` transitions in the ring buffer, ``fast_size`` the
    LFIW fast window (most recent insertions), ``batch_size`` N per update.
    ``total_steps`` counts environment steps summed over ``num_envs``.
    ``learners`` is the set of auxiliary learners compiled in (the union over
    every method that will share the program); ``None`` = those of ``method``.
    How the host drives the run (chunk length, evaluation and checkpoint
    cadence, the NaN test hook) is no part of it:
    :class:`foda_jax.runner.options.RunOptions`.
    """

    env: str = "pendulum"
    method: str = "sac"
    total_steps: int = dataclasses.field(default=20_000, metadata={"resume": True})
    num_envs: int = 1
    updates_per_step: float = 1.0  # gradient updates per env step (per env)
    warmup_steps: int = 1_000  # uniform random actions before learning
    batch_size: int = 128
    buffer_size: int = 100_000
    fast_size: int = 1_000
    hidden: Tuple[int, ...] = (128, 128)
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    foda_norm: str = "paper"
    learners: frozenset | None = None
    # dtype the networks' dense layers compute in: "float32", or "bfloat16"
    # (bf16 matmuls; parameters, optimiser states and losses stay float32).
    # Changes results at bf16 rounding, so a resume may not change it.
    matmul_dtype: str = "float32"
    # foda-lr (docs/methods.md, "foda-lr"): env steps (summed over envs)
    # between refreshes of the buffer's prefix log-ratio L (a refresh is two
    # actor forwards over the whole buffer); env steps before each refresh at
    # which pi_old is snapshotted (the policy change L measures; at most
    # lr_refresh_steps); rows per block of the refresh's forward
    lr_refresh_steps: int = 5_000
    lr_gap_steps: int = 1
    lr_block: int = 4_096
    brax_backend: str = "mjx"

    @property
    def active_learners(self) -> frozenset:
        """Auxiliary learners compiled into this program."""
        return self.learners if self.learners is not None else LEARNERS[self.method]

    @property
    def lr_refresh_iters(self) -> int:
        """Scan iterations between foda-lr refreshes: lr_refresh_steps / num_envs, at least 1."""
        return max(1, self.lr_refresh_steps // self.num_envs)

    @property
    def lr_gap_iters(self) -> int:
        """Scan iterations from foda-lr's pi_old snapshot to the refresh: lr_gap_steps / num_envs,
        in [1, lr_refresh_iters]."""
        return min(self.lr_refresh_iters, max(1, self.lr_gap_steps // self.num_envs))

    @property
    def updates_per_iter(self) -> int:
        """Gradient updates per scan iteration (one iteration = num_envs env steps)."""
        return max(0, int(round(self.updates_per_step * self.num_envs)))

    def validate(self) -> "Config":
        """Raise ConfigError with one line naming the first bad field."""
        if self.method not in METHODS:
            raise ConfigError(f"unknown method {self.method!r}; valid: {', '.join(METHODS)}")
        if self.foda_norm not in FODA_NORMS:
            raise ConfigError(f"foda_norm must be one of {FODA_NORMS}, got {self.foda_norm!r}")
        for f in ("total_steps", "num_envs", "batch_size", "buffer_size", "fast_size",
                  "lr_refresh_steps", "lr_gap_steps", "lr_block"):
            if getattr(self, f) <= 0:
                raise ConfigError(f"{f} must be positive, got {getattr(self, f)}")
        if not self.hidden or min(self.hidden) <= 0:
            raise ConfigError(f"hidden sizes must be positive, got {self.hidden}")
        if self.batch_size > self.buffer_size:
            raise ConfigError(f"batch_size {self.batch_size} exceeds buffer_size {self.buffer_size}")
        if self.fast_size > self.buffer_size:
            raise ConfigError(f"fast_size {self.fast_size} exceeds buffer_size {self.buffer_size}")
        if self.buffer_size % self.num_envs:
            raise ConfigError(f"buffer_size {self.buffer_size} must be a multiple of num_envs {self.num_envs}")
        if self.lr_gap_steps > self.lr_refresh_steps:
            raise ConfigError(f"lr_gap_steps {self.lr_gap_steps} exceeds lr_refresh_steps {self.lr_refresh_steps}")
        if self.updates_per_step < 0:
            raise ConfigError(f"updates_per_step must be >= 0, got {self.updates_per_step}")
        if not 0.0 < self.gamma < 1.0 or not 0.0 < self.tau <= 1.0:
            raise ConfigError("gamma must be in (0,1) and tau in (0,1]")
        if self.warmup_steps < 0:
            raise ConfigError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ConfigError(f"matmul_dtype must be one of {', '.join(MATMUL_DTYPES)}, got {self.matmul_dtype!r}")
        return self


@struct.dataclass
class Hyper:
    """Traced per-run scalars (float32); vmap over a stacked Hyper sweeps them."""

    omega_on: jnp.ndarray = 0.0  # 1: multiply w by the LFIW omega
    inv_eta0: jnp.ndarray = 0.0  # 1/eta0 of FoDA; 0: FoDA off (eta0 = inf)
    delta_c: jnp.ndarray = 1.0  # coefficient of C_t in Delta (0: foda-v)
    delta_v: jnp.ndarray = 1.0  # coefficient of (1 - term) V(s') - V(s0) in Delta (0: foda-c)
    lfiw_temp: jnp.ndarray = 5.0  # LFIW temperature T
    remert_on: jnp.ndarray = 0.0
    remert_k: jnp.ndarray = 3.0
    remert_b: jnp.ndarray = -0.3
    remert_lo: jnp.ndarray = 0.6
    remert_hi: jnp.ndarray = 1.5
    remern_on: jnp.ndarray = 0.0
    lr_on: jnp.ndarray = 0.0  # 1: multiply w by foda-lr's f_lr = max(0, 1 + L)
    per_alpha: jnp.ndarray = 0.6  # PER priority exponent
    per_beta: jnp.ndarray = 0.4  # PER importance-correction exponent


def default_eta0(norm: str) -> float:
    """Default eta0: 10 for the paper's normalisation, 7.5 for the authors' code's (docs/methods.md)."""
    return 10.0 if norm == "paper" else 7.5


def float32_problem(value: float) -> str | None:
    """Why ``value`` cannot stand as a divisor in the float32 program (it or its inverse is 0 or
    inf in float32, e.g. 1e-50, or 1e-39 whose inverse 1e39 overflows), else None."""
    for what, x in (("it", value), ("its inverse", 1.0 / value if value else float("inf"))):
        with np.errstate(over="ignore"):  # an overflow is what is looked for, not a warning
            x32 = float(np.float32(x))
        if x32 == 0.0 or not math.isfinite(x32):
            return f"{what} is {x32:g} in float32, the program's dtype"
    return None


def check_float32(name: str, value: float) -> None:
    """ConfigError (one line) if :func:`float32_problem` finds ``value`` (flag ``name``) unusable."""
    problem = float32_problem(value)
    if problem:
        raise ConfigError(f"{name} {value:g} is out of float32's range ({problem}); "
                          f"give a value between about 3e-39 and 3e38")


def hyper_for(method: str, eta0: float | None = None, lfiw_temp: float = 5.0,
              foda_norm: str = "paper", **extra) -> Hyper:
    """The Hyper point that makes the shared weight formula equal ``method``."""
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    eta0 = default_eta0(foda_norm) if eta0 is None else eta0
    if method in FODA_METHODS and not eta0 > 0:
        raise ConfigError(f"eta0 must be positive, got {eta0}")
    if method in FODA_METHODS and eta0 != float("inf"):  # inf: 1/eta0 = 0 exactly, FoDA's factor off
        check_float32("eta0", eta0)  # the program holds 1/eta0
    if not lfiw_temp > 0:
        raise ConfigError(f"lfiw temperature T must be positive, got {lfiw_temp}")
    check_float32("lfiw temperature T", lfiw_temp)  # omega divides the logits by it
    h = Hyper(
        omega_on=float(method in ("lfiw", "foda", "foda-c", "foda-v", "foda-lr", "remert", "remern")),
        inv_eta0=(1.0 / eta0) if method in FODA_METHODS else 0.0,
        delta_c=float(method != "foda-v"),
        delta_v=float(method != "foda-c"),
        lfiw_temp=float(lfiw_temp),
        remert_on=float(method == "remert"),
        remern_on=float(method == "remern"),
        lr_on=float(method == "foda-lr"),
    )
    h = h.replace(**{k: float(v) for k, v in extra.items()})
    return jax_floats(h)


def jax_floats(h: Hyper) -> Hyper:
    """Cast every Hyper field to a float32 array (keeps traced dtypes stable)."""
    import jax

    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), h)


INT32_MAX = 2**31 - 1
# Config fields a resumed run may change (docs/runs.md): those whose metadata says "resume";
# every other field is the run's identity and fixed.
RESUMABLE_FIELDS = tuple(f.name for f in dataclasses.fields(Config) if f.metadata.get("resume"))


def check_limits(cfg: Config) -> Config:
    """Checks beyond ``Config.validate``: counters fit int32.

    Raises ConfigError naming the field; returns ``cfg`` (validated) otherwise.
    """
    cfg.validate()
    for f in ("total_steps", "buffer_size"):  # step, pos and count are int32 in the state
        if getattr(cfg, f) > INT32_MAX:
            raise ConfigError(f"{f} {getattr(cfg, f)} exceeds the int32 limit {INT32_MAX}")
    return cfg


def changed_fields(saved: Config, new: Config, allowed=RESUMABLE_FIELDS):
    """Names of fields that differ between ``saved`` and ``new`` and may not change."""
    return [f.name for f in dataclasses.fields(Config)
            if f.name not in allowed and getattr(saved, f.name) != getattr(new, f.name)]


def config_dict(cfg: Config) -> dict:
    """A Config as a JSON-ready dict (tuples -> lists, the learner set sorted)."""
    d = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}
    d["learners"] = None if cfg.learners is None else sorted(cfg.learners)
    return d
