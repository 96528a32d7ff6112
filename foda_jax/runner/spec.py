"""What to run: R labelled runs of one Config, each with its own PRNG key and Hyper point."""
from __future__ import annotations

import dataclasses
from typing import Dict, List, Sequence

import jax
import jax.numpy as jnp

from foda_jax.config import FODA_METHODS, Config, Hyper, default_eta0, hyper_for


@dataclasses.dataclass
class RunSpec:
    """R labelled runs of one compiled program: a Config, R labels, stacked Hyper points and keys."""

    cfg: Config
    labels: List[Dict[str, object]]  # e.g. {"method": "foda", "seed": 0, "eta0": 10, "lfiw_temp": 5}
    hypers: Hyper  # stacked, leading axis R
    keys: jax.Array  # [R] PRNG keys

    @property
    def num_runs(self) -> int:
        """R, the number of runs."""
        return len(self.labels)


def stack_hypers(hypers: Sequence[Hyper]) -> Hyper:
    """Stack R Hyper points into one Hyper with a leading run axis."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *hypers)


def variant_name(method: str, eta0: float, sweep_eta0: bool) -> str:
    """Legend/grouping name of a run: the method, or ``foda eta0=5`` in an eta0 sweep."""
    return f"{method} eta0={eta0:g}" if sweep_eta0 and method == "foda" else method


def method_eta0s(method: str, eta0s: Sequence[float], foda_norm: str = "paper") -> List[float]:
    """The eta0 values ``method``'s runs take from the ``--eta0`` list ``eta0s``.

    foda sweeps them all. One value is every method's. Of several (a sweep),
    the ablations foda-c and foda-v take the default eta0 of ``foda_norm``
    (:func:`foda_jax.config.default_eta0`: 10, or 7.5 for the code's), and the
    methods that do not use eta0 keep the first value in their label.
    """
    if method == "foda":
        return list(eta0s)
    if method in FODA_METHODS and len(eta0s) > 1:
        return [default_eta0(foda_norm)]
    return list(eta0s[:1])


def labels(methods: Sequence[str], eta0s: Sequence[float], lfiw_temps: Sequence[float],
           seeds: Sequence[int], variants: bool = False, sweep_eta0: bool = False,
           foda_norm: str = "paper") -> List[Dict[str, object]]:
    """The labels of methods x eta0 x T x seeds, in that order (eta0 per :func:`method_eta0s`).

    ``variants``: add a ``variant`` entry (:func:`variant_name`), as the
    method comparison does. ``foda_norm`` decides the ablations' eta0 in a sweep.
    """
    out = []
    for method in methods:
        for eta0 in method_eta0s(method, eta0s, foda_norm):
            for temp in lfiw_temps:
                for seed in seeds:
                    label = {"method": method, "seed": int(seed), "eta0": float(eta0), "lfiw_temp": float(temp)}
                    if variants:
                        label["variant"] = variant_name(method, eta0, sweep_eta0)
                    out.append(label)
    return out


def hyper_of(label: Dict[str, object], foda_norm: str = "paper") -> Hyper:
    """The Hyper point of the run ``label`` names (its method at its eta0 and T; absent: the defaults)."""
    return hyper_for(str(label["method"]), eta0=label.get("eta0"), lfiw_temp=float(label.get("lfiw_temp", 5.0)),
                     foda_norm=foda_norm)


def run_spec(cfg: Config, run_labels: List[Dict[str, object]]) -> RunSpec:
    """The RunSpec of ``run_labels`` (from :func:`labels`): each run's Hyper, and PRNGKey(seed)."""
    hypers = [hyper_of(lab, cfg.foda_norm) for lab in run_labels]
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray([lab["seed"] for lab in run_labels]))
    return RunSpec(cfg, run_labels, stack_hypers(hypers), keys)
