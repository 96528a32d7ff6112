"""The jitted trainer: one ``update`` step (act, insert, learn) under ``lax.scan``.

* ``make_update(cfg)`` -> (init, update): ``init(key, hyper) -> TrainState``
  and ``update(state) -> (state, metrics)``, both pure (jit them, vmap them).
* ``make_train(cfg)`` -> ``train(key, hyper) -> (state, metrics)``: the whole
  run as one scan; ``jax.jit(jax.vmap(train))(keys, hypers)`` runs many seeds
  (and hyperparameters / methods) in one program.
* ``learn`` is the gradient step alone, shared with host-stepped families.

The modules, each one idea: :mod:`~foda_jax.train.state` (the run's
TrainState), :mod:`~foda_jax.train.phases` (which iterations learn),
:mod:`~foda_jax.train.weights` (the critic's weights),
:mod:`~foda_jax.train.learning` (the gradient updates),
:mod:`~foda_jax.train.chunk` (an iteration and the scans of them) and
:mod:`~foda_jax.train.evaluate` (the in-program evaluation). This package
re-exports their public names, and those of the experimental foda-lr's
refresh schedule (:mod:`foda_jax.experimental.foda_lr`, which the chunk
calls).

``python -m foda_jax.train`` runs the CLI (:mod:`foda_jax.cli`).
"""
from __future__ import annotations

from foda_jax.agent import build  # noqa: F401  (re-exported)
from foda_jax.envs.wrapper import EnvState, Transition, example_transition  # noqa: F401  (re-exported)
from foda_jax.experimental.foda_lr import maybe_refresh, refresh_log_ratio  # noqa: F401  (experimental)
from foda_jax.train.chunk import (RUN_AXIS, act, act_step, host_step, insert, make_chunk, make_train,  # noqa: F401
                                  make_update, update)
from foda_jax.train.evaluate import make_eval  # noqa: F401
from foda_jax.train.learning import freeze_diverged, learn, learn_many, learn_quietly, learn_steps  # noqa: F401
from foda_jax.train.phases import PHASES, chunk_phase, first_learning_iter, iters_total, warming_up  # noqa: F401
from foda_jax.train.state import (LEARNER_FIELDS, LOSS_NAMES, TrainState, all_finite, init_state,  # noqa: F401
                                  learners_of)
from foda_jax.train.weights import compute_weights  # noqa: F401
