"""``python -m foda_jax`` is ``python -m foda_jax.train``."""
from foda_jax.cli import main

raise SystemExit(main())
