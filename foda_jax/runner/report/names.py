"""Run names: one scheme for every place a run is named, and choosing a run by name.

A program's runs are labelled dicts (``{"method": "foda", "seed": 1,
"eta0": 10.0, "lfiw_temp": 5.0}``, kept in every checkpoint's metadata). A
run's name is its *group* (its method, and the hyperparameters the program
sweeps for that method) and its seed, joined by ``_``::

    sac_seed0     foda_seed1     foda_eta0-5_seed0     foda-c_seed0     lfiw_temp-2.5_seed3

The same name is the stem of a comparison's per-run CSV (``foda_eta0-5_seed0.csv``),
the run's TensorBoard and policy-export directory, its W&B prefix and what the
console prints. A hyperparameter is named only where the program sweeps it:
``eta0`` for the FoDA family (foda, foda-c, foda-v) when that method's runs
take several values, or when a comparison labels the run an eta0 sweep's
(its ``variant``, ``foda eta0=5``, :func:`foda_jax.runner.spec.variant_name`);
the LFIW temperature (``temp``) for the methods that use omega when their runs
take several values. Numbers are written as ``format(x, "g")`` (``10``,
``7.5``). The group is what logs and the console report separately.
:func:`select_run` picks a run by index, by name, by a partial name
(``"foda_seed1"``) or by a dict of label values; :func:`parse_name` also reads
the names of older run directories (``foda-eta0_10-seed1``).
"""
from __future__ import annotations

from typing import Dict, List, Mapping, Sequence, Union

from foda_jax.config import FODA_METHODS, METHODS, ConfigError

DEFAULT_TEMP = 5.0
# the methods whose weight multiplies the LFIW omega (and so read its temperature T)
USES_OMEGA = ("lfiw", "foda", "foda-c", "foda-v", "foda-lr", "remert", "remern")
SEP = "_"  # between a name's parts; a part's key and value are joined by "-"
# name token key -> label key
TOKEN_KEYS = {"eta0": "eta0", "temp": "lfiw_temp"}

Label = Mapping[str, object]
RunChoice = Union[int, str, Mapping[str, object], None]


class RunChoiceError(ConfigError):
    """No run, or more than one, matches the choice; one line, CLI exit 2."""


def number(x) -> str:
    """A hyperparameter value as a name writes it: 10.0 -> "10", 7.5 -> "7.5" (``format(x, "g")``)."""
    return format(float(x), "g")


def _varies(labels: Sequence[Label], key: str, method: str) -> bool:
    """Whether ``key`` takes more than one value among the runs of ``method``."""
    return len({str(lab.get(key)) for lab in labels if lab.get("method") == method}) > 1


def names_eta0(label: Label, labels: Sequence[Label] = ()) -> bool:
    """Whether the run's name states its eta0: a FoDA-family run of an eta0 sweep.

    A labelled ``variant`` (a comparison's) decides; otherwise the sweep is
    several eta0 values among the runs of the run's method in ``labels``.
    """
    if "variant" in label:
        return " eta0=" in str(label["variant"])
    return label.get("method") in FODA_METHODS and label.get("eta0") is not None and _varies(
        labels, "eta0", str(label.get("method")))


def names_temp(label: Label, labels: Sequence[Label] = ()) -> bool:
    """Whether the run's name states its LFIW temperature: a method using omega, in a sweep of T."""
    return (label.get("method") in USES_OMEGA and label.get("lfiw_temp") is not None
            and _varies(labels, "lfiw_temp", str(label.get("method"))))


def group_name(label: Label, labels: Sequence[Label] = ()) -> str:
    """The run's method and the hyperparameters the program sweeps for it: ``"foda"``, ``"foda_eta0-5"``.

    ``labels``: every run of the program (decides what is swept).
    """
    parts = [str(label.get("method", "run"))]
    if names_eta0(label, labels):
        parts.append(f"eta0-{number(label['eta0'])}")
    if names_temp(label, labels):
        parts.append(f"temp-{number(label['lfiw_temp'])}")
    return SEP.join(parts)


def run_name(label: Label, labels: Sequence[Label] = (), r: int = 0) -> str:
    """The run's name, ``<group>_seed<k>`` (:func:`group_name`); ``r`` stands in for a missing seed.

    Not made unique: :func:`run_names` is, for a whole program.
    """
    return f"{group_name(label, labels)}{SEP}seed{int(label.get('seed', r))}"


def run_names(labels: Sequence[Label]) -> List[str]:
    """One unique name per run (:func:`run_name`; ``_runR`` appended to any repeated name)."""
    names = [run_name(lab, labels, r) for r, lab in enumerate(labels)]
    return [f"{n}{SEP}run{r}" if names.count(n) > 1 else n for r, n in enumerate(names)]


def _parse_token(tok: str, out: Dict[str, object]) -> bool:
    """Read one name token into ``out``; False if it is not one (``foda``, ``seed1``, ``run2``, ``eta0-5``)."""
    if tok in METHODS:
        out["method"] = tok
    elif tok.startswith("seed") and tok[4:].isdigit():
        out["seed"] = int(tok[4:])
    elif tok.startswith("run") and tok[3:].isdigit():
        out["_index"] = int(tok[3:])
    else:
        key, sep, value = tok.partition("-")
        if not sep or key not in TOKEN_KEYS:
            return False
        try:
            out[TOKEN_KEYS[key]] = float(value)
        except ValueError:
            return False
    return True


def _parse_legacy(text: str) -> Dict[str, object]:
    """The label values an older run name states (``foda-eta0_10-seed1``, ``sac-seed0-run1``),
    or KeyError: parts split on "-" (a hyphenated method kept whole), keys and values joined by "_"."""
    parts, out = text.split("-"), {}
    while parts:
        tok = parts.pop(0)
        if parts and f"{tok}-{parts[0]}" in METHODS:
            tok = f"{tok}-{parts.pop(0)}"
        key, sep, value = tok.partition("_")
        if sep and key in TOKEN_KEYS:
            tok = f"{key}-{value}"
        elif sep:
            raise KeyError(tok)
        if not _parse_token(tok, out):
            raise KeyError(tok)
    return out


def parse_name(text: str) -> Dict[str, object]:
    """The label values a (partial) run name states: ``"foda_seed1"`` -> {method: foda, seed: 1}.

    Older names (``foda-eta0_10-seed1``, ``foda-seed1``) are read too. Raises
    RunChoiceError naming the first token it cannot read.
    """
    out: Dict[str, object] = {}
    for tok in text.split(SEP):
        if not _parse_token(tok, out):
            try:
                return _parse_legacy(text)
            except KeyError:
                raise RunChoiceError(f"cannot read {tok!r} in run name {text!r} (expected a method, "
                                     f"seedN, eta0-X or temp-X, joined by {SEP!r})") from None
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
