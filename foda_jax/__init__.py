"""foda_jax: Foresight Distribution Adjustment for off-policy RL, in JAX.

Entry points: ``python -m foda_jax.train`` (CLI), :func:`make_update` (the
jitted step for notebooks), :func:`make_train` (a whole run, vmappable).
"""


def make_update(cfg, agent=None):
    """(init, update) jitted for ``cfg``; see :func:`foda_jax.train.make_update`."""
    from foda_jax import train

    return train.make_update(cfg, agent)


def make_train(cfg, agent=None):
    """``train(key, hyper)`` for ``cfg``; see :func:`foda_jax.train.make_train`."""
    from foda_jax import train

    return train.make_train(cfg, agent)
