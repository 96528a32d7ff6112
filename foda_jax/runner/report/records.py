"""Each run's own record: what one run of a many-run program is, wherever a run is described.

A program compiles ONE static Config for its R runs: its ``method`` is the
first run's and its ``learners`` the union of every run's. A run is its
label's method, seed and grid point. :func:`run_record` is run r's record,
used by policy exports (``policy.json``), :func:`foda_jax.load_policy`'s
``Policy.record``, TensorBoard's hparams, the W&B config and
``run_info.json``'s ``runs``::

    {"name": "foda_seed0", "method": "foda", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0,
     "learners": ["disc", "value"], "env": "pendulum", ...}   # then the shared Config fields

It states only the Hyper fields the run's method reads (:data:`HYPER_FIELDS`:
eta0 for the FoDA family, the LFIW temperature where omega is used, ReMERT's
and PER's constants for those), and the learners its method uses
(``config.LEARNERS``), not the program's union: a SAC run's record has no
eta0 and learners ``[]``. :func:`run_config` is the run's own Config (its
method and learners), what a loaded policy carries.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

from foda_jax.config import FODA_METHODS, LEARNERS, Config, config_dict, default_eta0
from foda_jax.runner.report import names
from foda_jax.runner.spec import hyper_of

# Config fields that differ between a program's runs (the record states the run's own)
PER_RUN_CONFIG = ("method", "learners")
# Hyper fields a record states, each with the methods whose weight or sampling reads it
# (eta0 stands for the Hyper's 1/eta0)
HYPER_FIELDS = (
    ("eta0", FODA_METHODS),
    ("lfiw_temp", names.USES_OMEGA),
    ("remert_k", ("remert",)), ("remert_b", ("remert",)), ("remert_lo", ("remert",)), ("remert_hi", ("remert",)),
    ("per_alpha", ("per",)), ("per_beta", ("per",)),
)

ConfigLike = Union[Config, Mapping[str, object], None]


def run_config(cfg: Config, label: Mapping[str, object]) -> Config:
    """``cfg`` (a program's) as the run ``label`` names sees it: its own method and learners."""
    method = str(label["method"])
    return dataclasses.replace(cfg, method=method, learners=LEARNERS[method])


@functools.lru_cache(maxsize=256)
def _hyper_values(method: str, eta0: Optional[float], lfiw_temp: float, foda_norm: str) -> Dict[str, float]:
    """Every field of the Hyper point of (method, eta0, T), as the shortest decimal of its float32."""
    h = hyper_of({"method": method, "eta0": eta0, "lfiw_temp": lfiw_temp}, foda_norm)
    return {f.name: float(str(np.float32(getattr(h, f.name)))) for f in dataclasses.fields(h)}


def hyper_fields(label: Mapping[str, object], foda_norm: str = "paper") -> Dict[str, float]:
    """The Hyper values the run's method reads (:data:`HYPER_FIELDS`), from its Hyper point.

    eta0 and the temperature are the label's own values (the default where absent).
    """
    method = str(label["method"])
    eta0 = float(label["eta0"]) if label.get("eta0") is not None else default_eta0(foda_norm)
    temp = float(label.get("lfiw_temp", 5.0))
    values = {**_hyper_values(method, eta0, temp, foda_norm), "eta0": eta0, "lfiw_temp": temp}
    return {field: values[field] for field, methods in HYPER_FIELDS if method in methods}


def _as_dict(config: ConfigLike) -> Dict[str, object]:
    """A Config, its dict (:func:`config_dict`) or None as a dict."""
    if config is None:
        return {}
    return config_dict(config) if isinstance(config, Config) else dict(config)


def shared_config(config: ConfigLike) -> Dict[str, object]:
    """The Config fields every run of the program shares (all but :data:`PER_RUN_CONFIG`)."""
    return {k: v for k, v in _as_dict(config).items() if k not in PER_RUN_CONFIG}


def run_record(config: ConfigLike, labels: Sequence[Mapping[str, object]], r: int) -> Dict[str, object]:
    """Run ``r``'s own record: name, method, seed, its comparison variant (if labelled), the Hyper
    fields its method reads, the learners it uses, then the shared Config fields.

    ``config``: the program's Config (or its dict; None: no Config fields);
    ``labels``: every run of the program (the name depends on what it sweeps).
    """
    label = labels[r]
    method = str(label["method"])
    shared = shared_config(config)
    rec: Dict[str, object] = {"name": names.run_names(labels)[r], "method": method,
                              "seed": int(label.get("seed", r))}
    if "variant" in label:
        rec["variant"] = label["variant"]
    rec.update(hyper_fields(label, str(shared.get("foda_norm", "paper"))))
    rec["learners"] = sorted(LEARNERS[method])
    rec.update(shared)
    return rec


def run_records(config: ConfigLike, labels: Sequence[Mapping[str, object]]) -> List[Dict[str, object]]:
    """:func:`run_record` of every run of the program, in run order."""
    return [run_record(config, labels, r) for r in range(len(labels))]
