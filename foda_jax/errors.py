"""The package's error for bad input: :class:`ConfigError` (``foda_jax.config`` re-exports it)."""


class ConfigError(ValueError):
    """A bad configuration value; the CLI prints it on one line, exit 2."""
