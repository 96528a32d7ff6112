"""Readable names for the runs of one program, and choosing a run by name.

A program's runs are labelled dicts (``{"method": "foda", "seed": 1,
"eta0": 10.0, "lfiw_temp": 5.0}``, kept in every checkpoint's metadata). Their
name is the method, the hyperparameters that method uses, and the seed::

    sac-seed0            foda-eta0_10-seed1        lfiw-temp_2.5-seed0      foda-c-eta0_10-seed0

``eta0`` is named for FoDA and its ablations (foda-c, foda-v) always; the LFIW temperature (``temp``) for the
methods that use omega (lfiw, foda, foda-c, foda-v, remert, remern) when it is not the default
5 or differs between the program's runs. The name without the seed is the
run's *group* (one method at one grid point): logs and the console report
groups separately. :func:`select_run` picks a run by index, by name, by a
partial name (``"foda-seed1"``) or by a dict of label values.
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Sequence, Union

from foda_jax.config import FODA_METHODS, METHODS, ConfigError

DEFAULT_TEMP = 5.0
USES_OMEGA = ("lfiw", "foda", "foda-c", "foda-v", "remert", "remern")
# name token key -> label key
TOKEN_KEYS = {"eta0": "eta0", "temp": "lfiw_temp", "seed": "seed"}

Label = Mapping[str, object]
RunChoice = Union[int, str, Mapping[str, object], None]


class RunChoiceError(ConfigError):
    """No run, or more than one, matches the choice; one line, CLI exit 2."""


def _number(x) -> str:
    """10.0 -> "10", 7.5 -> "7.5" (no trailing zeros)."""
    f = float(x)
    return str(int(f)) if f.is_integer() else repr(f)


def _varies(labels: Sequence[Label], key: str, method: str) -> bool:
    """Whether ``key`` takes more than one value among the runs of ``method``."""
    return len({str(lab.get(key)) for lab in labels if lab.get("method") == method}) > 1


def group_name(label: Label, labels: Sequence[Label] = ()) -> str:
    """The run's method and the hyperparameters it uses, e.g. ``"foda-eta0_10"`` (no seed).

    ``labels``: every run of the program (decides whether ``temp`` is named).
    """
    method = str(label.get("method", "run"))
    parts = [method]
    if method in FODA_METHODS and label.get("eta0") is not None:
        parts.append(f"eta0_{_number(label['eta0'])}")
    temp = label.get("lfiw_temp")
    if method in USES_OMEGA and temp is not None and (
            float(temp) != DEFAULT_TEMP or _varies(labels, "lfiw_temp", method)):
        parts.append(f"temp_{_number(temp)}")
    return "-".join(parts)


def run_names(labels: Sequence[Label]) -> List[str]:
    """One unique name per run (``group-seedN``; ``-runR`` appended to any repeated name)."""
    names = [f"{group_name(lab, labels)}-seed{lab.get('seed', r)}" for r, lab in enumerate(labels)]
    return [f"{n}-run{r}" if names.count(n) > 1 else n for r, n in enumerate(names)]


def _tokens(text: str) -> List[str]:
    """``text`` split on "-", a method named with a hyphen (foda-c, foda-lr) kept whole."""
    parts, out = text.split("-"), []
    while parts:
        tok = parts.pop(0)
        if parts and f"{tok}-{parts[0]}" in METHODS:
            tok = f"{tok}-{parts.pop(0)}"
        out.append(tok)
    return out


def parse_name(text: str) -> Dict[str, object]:
    """The label values a (partial) run name states: ``"foda-seed1"`` -> {method: foda, seed: 1}.

    Raises RunChoiceError naming the first token it cannot read.
    """
    out: Dict[str, object] = {}
    for tok in _tokens(text):
        if tok in METHODS:
            out["method"] = tok
        elif tok.startswith("seed") and tok[4:].isdigit():
            out["seed"] = int(tok[4:])
        elif tok.startswith("run") and tok[3:].isdigit():
            out["_index"] = int(tok[3:])
        elif "_" in tok and tok.split("_", 1)[0] in TOKEN_KEYS:
            key, value = tok.split("_", 1)
            try:
                out[TOKEN_KEYS[key]] = float(value)
            except ValueError:
                raise RunChoiceError(f"cannot read {tok!r} in run name {text!r}") from None
        else:
            raise RunChoiceError(f"cannot read {tok!r} in run name {text!r} (expected a method, "
                                 f"seedN, eta0_X or temp_X)")
    return out


def _matches(label: Label, want: Mapping[str, object]) -> bool:
    """Whether every key of ``want`` has that value in ``label`` (numbers compared as floats)."""
    for k, v in want.items():
        have = label.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and isinstance(have, (int, float)):
            if float(have) != float(v):
                return False
        elif str(have) != str(v):
            return False
    return True


def select_run(labels: Sequence[Label], run: RunChoice) -> int:
    """The index of the run ``run`` names among ``labels``.

    ``run``: None (the only run), an index, a full or partial name
    (:func:`run_names`, :func:`parse_name`) or a dict of label values. Raises
    RunChoiceError (listing the runs) if none or several match.
    """
    names = run_names(labels)
    listing = ", ".join(f"{r}: {n}" for r, n in enumerate(names))
    if run is None:
        if len(labels) == 1:
            return 0
        raise RunChoiceError(f"the program has {len(labels)} runs; choose one by index or name ({listing})")
    if isinstance(run, bool):
        raise RunChoiceError(f"run must be an index, a name or a dict, got {run!r}")
    if isinstance(run, int) or (isinstance(run, str) and run.isdigit()):
        r = int(run)
        if not 0 <= r < len(labels):
            raise RunChoiceError(f"run index {r} is out of range; the runs are {listing}")
        return r
    if isinstance(run, str) and run in names:
        return names.index(run)
    want = dict(parse_name(run)) if isinstance(run, str) else dict(run)
    index = want.pop("_index", None)
    hits = [r for r, lab in enumerate(labels) if _matches(lab, want) and index in (None, r)]
    if len(hits) == 1:
        return hits[0]
    if not hits:
        raise RunChoiceError(f"no run matches {run!r}; the runs are {listing}")
    raise RunChoiceError(f"{run!r} matches {len(hits)} runs ({', '.join(names[r] for r in hits)}); "
                         f"name one of them")
