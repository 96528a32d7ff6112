"""Aggregate statistics; the implementation lives in :mod:`foda_jax.analysis.stats`."""
from foda_jax.analysis.stats import *  # noqa: F401,F403
