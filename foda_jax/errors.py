"""The package's error for bad input, :class:`ConfigError` (``foda_jax.config`` re-exports it), and
:func:`one_line`, how every command prints an error."""


class ConfigError(ValueError):
    """A bad configuration value; the CLI prints it on one line, exit 2."""


def one_line(e: BaseException) -> str:
    """The first line of ``e``'s message (its type's name when it has none)."""
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__
