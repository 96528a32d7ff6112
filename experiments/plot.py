"""``python -m experiments.plot RESULTS_DIR``; the implementation lives in :mod:`foda_jax.analysis.plot`."""
from foda_jax.analysis.plot import *  # noqa: F401,F403
from foda_jax.analysis.plot import main, redraw  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
