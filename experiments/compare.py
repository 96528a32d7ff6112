"""``python -m experiments.compare``: the method comparison of :mod:`foda_jax.compare`."""
from foda_jax.compare import main

if __name__ == "__main__":
    raise SystemExit(main())
