"""``python -m experiments.stability RESULTS_DIR [--from A --to B]``; the implementation lives in
:mod:`foda_jax.analysis.stability`."""
from foda_jax.analysis.stability import *  # noqa: F401,F403
from foda_jax.analysis.stability import main  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
