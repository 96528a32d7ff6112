"""foda_jax: Foresight Distribution Adjustment for off-policy RL, in JAX.

Entry points: ``python -m foda_jax.train`` (CLI), :func:`make_update` (the
jitted step for notebooks), :func:`make_train` (a whole run, vmappable),
:func:`fit` (train in one call, into a run directory), :func:`load_policy` (a trained run's actor as a jitted ``obs -> action``) and
``python -m foda_jax.evaluate`` (its returns, an HTML page or a video).
"""
from foda_jax._version import __version__  # noqa: F401


def make_update(cfg, agent=None):
    """(init, update) jitted for ``cfg``; see :func:`foda_jax.train.make_update`."""
    from foda_jax import train

    return train.make_update(cfg, agent)


def make_train(cfg, agent=None, run_axis=None):
    """``train(key, hyper)`` for ``cfg``; for many runs ``jax.vmap(make_train(cfg, run_axis="run"),
    axis_name="run")``; see :func:`foda_jax.train.make_train`."""
    from foda_jax import train

    return train.make_train(cfg, agent, run_axis)


def fit(env="pendulum", method="foda", seeds=1, steps=None, run_dir=None, callback=None, progress=False,
        **options):
    """Train in one call, as the CLI does, into a run directory; see :func:`foda_jax.fitting.fit`."""
    from foda_jax import fitting

    return fitting.fit(env, method, seeds, steps, run_dir, callback, progress, **options)


def load_policy(run_dir, run=None, step=None, deterministic=True, source="auto"):
    """One run's trained actor as a jitted ``obs -> action``; see :func:`foda_jax.policy.load_policy`."""
    from foda_jax import policy

    return policy.load_policy(run_dir, run=run, step=step, deterministic=deterministic, source=source)
