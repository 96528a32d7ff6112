"""Names -> EnvSpec. An unknown name raises one line listing the valid names."""
from __future__ import annotations

from typing import Callable, Dict, List

from foda_jax.envs.base import EnvSpec
from foda_jax.envs.builtin import BUILTIN


class UnknownEnvError(ValueError):
    """Raised for an environment name that no family provides."""


def _families() -> Dict[str, Callable[..., EnvSpec]]:
    table: Dict[str, Callable[..., EnvSpec]] = dict(BUILTIN)
    from foda_jax.envs import sim_names  # light: names only, no heavy imports

    for name in sim_names.BRAX:
        table[name] = lambda n=name, **kw: _brax(n, **kw)
    for name in sim_names.DMC:
        table[name] = lambda n=name, **kw: _playground(n, **kw)
    for name in sim_names.METAWORLD:
        table[name] = lambda n=name, **kw: _metaworld(n, **kw)
    return table


def _brax(name, **kw):
    from foda_jax.envs import brax_env

    return brax_env.make(name, **kw)


def _playground(name, **kw):
    from foda_jax.envs import playground_env

    return playground_env.make(name, **kw)


def _metaworld(name, **kw):
    from foda_jax.envs import metaworld_env

    return metaworld_env.make(name, **kw)


def valid_names() -> List[str]:
    """All registered environment names, sorted."""
    return sorted(_families())


def make(name: str, **kwargs) -> EnvSpec:
    """Build the EnvSpec for ``name``; kwargs go to the family adapter."""
    table = _families()
    if name not in table:
        raise UnknownEnvError(f"unknown env {name!r}; valid names: {', '.join(sorted(table))}")
    return table[name](**kwargs)
