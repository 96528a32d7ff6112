"""``python -m foda_jax.train``: the command line of :mod:`foda_jax.cli`."""
from foda_jax.cli import main

raise SystemExit(main())
