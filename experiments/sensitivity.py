"""``python -m experiments.sensitivity``; the implementation lives in :mod:`foda_jax.sensitivity`
(console script ``foda-sensitivity``)."""
from foda_jax.sensitivity import main, parser  # noqa: F401

if __name__ == "__main__":
    raise SystemExit(main())
