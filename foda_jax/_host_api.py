"""The host-side modules the policy tools read (checkpoints, run info), imported in one place."""
from foda_jax import checkpoint  # noqa: F401
from foda_jax.runinfo import config_dict  # noqa: F401
