"""``python -m experiments.agreement DIR_A DIR_B``; the implementation lives in :mod:`foda_jax.analysis.agreement`."""
from foda_jax.analysis.agreement import *  # noqa: F401,F403
from foda_jax.analysis.agreement import main  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
