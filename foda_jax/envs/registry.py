"""Names -> EnvSpec, for our names and the simulators' own spellings.

Every task has one name of ours (``cheetah-run``, ``reach``), the one stored
in configs, run directories and result tables. The registry also accepts
MuJoCo Playground's DM Control names (``CheetahRun``) and MetaWorld's
(``reach-v3``) and turns them into ours once, in :func:`canonical`; an unknown
name raises :class:`UnknownEnvError` with one line listing what exists by
family and the closest names.

Listing is cheap: the builtin, Brax and DM Control names are constants, and
MetaWorld's come from the installed package (:func:`sim_names.metaworld_tasks`,
imported only when a name is not found in the other families or a full
listing is asked for); no MuJoCo model is built.
"""
from __future__ import annotations

import difflib
from typing import Callable, Dict, List, Optional

from foda_jax.envs import sim_names
from foda_jax.envs.base import EnvSpec
from foda_jax.envs.builtin import BUILTIN

DOCS = "docs/environments.md"


class UnknownEnvError(ValueError):
    """Raised for an environment name that no family provides."""


def _metaworld_aliases() -> Dict[str, str]:
    """MetaWorld's own names -> ours (``reach-v3`` -> ``reach``); {} without metaworld."""
    return {name + sim_names.METAWORLD_SUFFIX: name for name in sim_names.metaworld_tasks()}


def _cheap_family(name: str) -> Optional[str]:
    """The family of one of OUR names among builtin / Brax / DM Control (no import), else None."""
    if name in BUILTIN:
        return "builtin"
    if name in sim_names.BRAX:
        return "brax"
    if name in sim_names.DMC_TO_PLAYGROUND:
        return "playground"
    return None


def lookup(name: str) -> Optional[str]:
    """Our name of task ``name`` (ours or a simulator's own spelling), or None if none has it."""
    if _cheap_family(name) is not None:
        return name
    if name in sim_names.PLAYGROUND_TO_DMC:
        return sim_names.PLAYGROUND_TO_DMC[name]
    if name in sim_names.metaworld_tasks():
        return name
    return _metaworld_aliases().get(name)


def canonical(name: str) -> str:
    """Our name of task ``name`` (``CheetahRun`` -> ``cheetah-run``, ``reach-v3`` -> ``reach``).

    Raises :class:`UnknownEnvError` (one line, see :func:`unknown_message`)
    if no family has the name.
    """
    ours = lookup(name)
    if ours is None:
        raise UnknownEnvError(unknown_message(name))
    return ours


def family_of(name: str) -> Optional[str]:
    """``"builtin"``, ``"brax"``, ``"playground"`` or ``"host"`` (MetaWorld) for a known name, else None."""
    ours = lookup(name)
    if ours is None:
        return None
    return _cheap_family(ours) or "host"


def valid_names() -> List[str]:
    """All registered task names in OUR spelling, sorted (aliases: :func:`aliases`)."""
    return sorted([*BUILTIN, *sim_names.BRAX, *sim_names.DMC, *sim_names.metaworld_tasks()])


def aliases() -> Dict[str, str]:
    """Every accepted simulator spelling -> our name (Playground DM Control and MetaWorld)."""
    return {**sim_names.PLAYGROUND_TO_DMC, **_metaworld_aliases()}


def unknown_message(name: str) -> str:
    """One line for an unknown ``name``: close matches (difflib, one spelling per task),
    then what exists, family by family."""
    known = aliases()
    spellings = valid_names() + sorted(known)
    by_lower = {s.lower(): s for s in spellings}
    close: Dict[str, str] = {}  # our name -> the closest spelling of it
    for match in difflib.get_close_matches(name.lower(), list(by_lower), n=6, cutoff=0.6):
        spelling = by_lower[match]
        close.setdefault(known.get(spelling, spelling), spelling)
    head = f"unknown env {name!r}; "
    if close:
        head += f"did you mean {' or '.join(list(close.values())[:3])}? "
    tasks = sim_names.metaworld_tasks()
    examples = [t for t in _METAWORLD_EXAMPLES if t in tasks] or list(tasks[:3])
    metaworld = (f"MetaWorld: {len(tasks)} tasks (e.g. {', '.join(examples)}; or {examples[0]}"
                 f"{sim_names.METAWORLD_SUFFIX})" if tasks else
                 "MetaWorld: not installed (pip install -e '.[metaworld]')")
    families = [f"built-in: {', '.join(BUILTIN)}", f"Brax: {', '.join(sim_names.BRAX)}",
                f"DM Control: {', '.join(sim_names.DMC)} (or Playground's CheetahRun, ...)", metaworld]
    return head + "; ".join(families) + f"; see {DOCS}"


_METAWORLD_EXAMPLES = ("reach", "push", "pick-place")


def _brax(name, **kw):
    from foda_jax.envs import brax_env

    return brax_env.make(name, **kw)


def _playground(name, **kw):
    from foda_jax.envs import playground_env

    return playground_env.make(name, **kw)


def _metaworld(name, **kw):
    from foda_jax.envs import metaworld_env

    return metaworld_env.make(name, **kw)


_BUILDERS: Dict[str, Callable[..., EnvSpec]] = {"brax": _brax, "playground": _playground, "host": _metaworld}


def make(name: str, **kwargs) -> EnvSpec:
    """Build the EnvSpec of task ``name`` (any accepted spelling; ``spec.name`` is ours).

    ``kwargs`` go to the family adapter. Raises :class:`UnknownEnvError` for
    an unknown name.
    """
    ours = canonical(name)
    family = family_of(ours)
    if family == "builtin":
        return BUILTIN[ours](**kwargs)
    return _BUILDERS[family](ours, **kwargs)
