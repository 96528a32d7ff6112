"""Policy-only exports: each run's actor parameters, its Config and label (KB to MB).

A checkpoint holds the whole TrainState, replay buffer included (GBs at the
paper's sizes); an export holds what acting needs. Layout, per run (its
name from :func:`foda_jax.runner.report.names.run_names`)::

    RUN_DIR/policies/runs.json                  labels and names of the program's runs
    RUN_DIR/policies/<run name>/<env_step>/
        actor.npz                               actor parameters, one array per leaf
        policy.json                             format, version, the run's own Config (its method
                                                and learners) and record, label, env step, eval
                                                return, obs/act sizes, sha256 of actor.npz
    RUN_DIR/policies/<run name>/best.json       env step and eval return of the best export

:func:`write` keeps the newest ``keep`` exports of every run plus its best
by eval return (never deleted while it is the best); the training loops
call it at each evaluation through :class:`Exporter`. Each export is written
to a temporary directory and renamed, so a kill mid-write leaves no partial
export; :func:`read` verifies the checksum.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import shutil
from typing import Dict, List, Optional, Sequence, Tuple

import jax
import numpy as np

from foda_jax.runner.report import names, records
from foda_jax.runner.rundir import atomic
from foda_jax.runner.rundir.runinfo import config_dict
from foda_jax.config import ConfigError

FORMAT = "foda_jax.policy"
FORMAT_VERSION = 1
SUBDIR = "policies"
RUNS_FILE = "runs.json"
BEST_FILE = "best.json"
PARAMS_FILE = "actor.npz"
META_FILE = "policy.json"


class PolicyError(ConfigError):
    """A missing, foreign or corrupt policy export; one line, CLI exit 2."""


def policies_dir(run_dir: str) -> str:
    """``RUN_DIR/policies``."""
    return os.path.join(os.path.abspath(run_dir), SUBDIR)


def flatten_params(params) -> Dict[str, np.ndarray]:
    """A nested dict of arrays as ``{"params/MLP_0/Dense_0/kernel": array}``."""
    out = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        out["/".join(str(getattr(k, "key", k)) for k in path)] = np.asarray(leaf)
    return out


def unflatten_params(flat: Dict[str, np.ndarray]) -> dict:
    """Inverse of :func:`flatten_params`."""
    out: dict = {}
    for name, leaf in flat.items():
        *parents, last = name.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = leaf
    return out


def actor_sizes(params) -> Tuple[int, int]:
    """(obs_dim, act_dim) of an Actor's parameters (first kernel's input, last bias / 2)."""
    dense = params["params"]["MLP_0"]
    layers = sorted(dense, key=lambda k: int(k.split("_")[-1]))
    return int(np.shape(dense[layers[0]]["kernel"])[-2]), int(np.shape(dense[layers[-1]]["bias"])[-1]) // 2


def _npz_bytes(params) -> bytes:
    """``params`` as the bytes of an uncompressed .npz."""
    buf = io.BytesIO()
    np.savez(buf, **flatten_params(params))
    return buf.getvalue()


def _atomic_json(path: str, obj) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def steps(run_dir: str, name: str) -> List[int]:
    """Env steps of run ``name``'s finished exports, ascending."""
    d = os.path.join(policies_dir(run_dir), name)
    if not os.path.isdir(d):
        return []
    return sorted(int(n) for n in os.listdir(d)
                  if n.isdigit() and os.path.exists(os.path.join(d, n, META_FILE)))


def best(run_dir: str, name: str) -> Optional[dict]:
    """``{"env_step", "eval_return"}`` of run ``name``'s best export, or None."""
    path = os.path.join(policies_dir(run_dir), name, BEST_FILE)
    if not os.path.exists(path):
        return None
    return atomic.read_json(path, PolicyError)


def write_one(run_dir: str, cfg, labels: Sequence[dict], r: int, params, env_step: int,
              eval_return: Optional[float], keep: int = 3) -> str:
    """Export run ``r``'s actor ``params`` (one run's, unstacked) at ``env_step``; returns its directory.

    Updates the run's best export if ``eval_return`` beats it, then deletes
    exports beyond the newest ``keep`` except the best.
    """
    if keep < 1:
        raise ConfigError(f"policy exports kept must be >= 1, got {keep}")
    name = names.run_names(labels)[r]
    run_root = os.path.join(policies_dir(run_dir), name)
    os.makedirs(run_root, exist_ok=True)
    blob = _npz_bytes(jax.device_get(params))
    obs_dim, act_dim = actor_sizes(params)
    ret = None if eval_return is None or not math.isfinite(float(eval_return)) else float(eval_return)
    meta = {"format": FORMAT, "version": FORMAT_VERSION, "env_step": int(env_step), "run": int(r),
            "name": name, "label": dict(labels[r]), "config": config_dict(records.run_config(cfg, labels[r])),
            "record": records.run_record(cfg, labels, r), "eval_return": ret,
            "obs_dim": obs_dim, "act_dim": act_dim, "sha256": hashlib.sha256(blob).hexdigest()}
    final = os.path.join(run_root, str(int(env_step)))
    tmp = f"{final}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    with open(os.path.join(tmp, PARAMS_FILE), "wb") as f:
        f.write(blob)
    with open(os.path.join(tmp, META_FILE), "w") as f:
        json.dump(meta, f, indent=1)
    shutil.rmtree(final, ignore_errors=True)  # a resumed run re-exports the same step
    os.replace(tmp, final)
    old = best(run_dir, name)
    if ret is not None and (old is None or old.get("eval_return") is None or ret > old["eval_return"]
                            or old["env_step"] not in steps(run_dir, name)):
        _atomic_json(os.path.join(run_root, BEST_FILE), {"env_step": int(env_step), "eval_return": ret})
    _prune(run_dir, name, keep)
    return final


def write(run_dir: str, cfg, labels: Sequence[dict], actor_params, env_step: int,
          evals: Optional[Sequence[float]] = None, keep: int = 3) -> List[str]:
    """Export every run of run-stacked actor params ([R, ...] leaves) at ``env_step``.

    ``evals`` [R]: each run's eval return (None: no best is updated). Writes
    ``policies/runs.json`` and returns the export directories.
    """
    root = policies_dir(run_dir)
    os.makedirs(root, exist_ok=True)
    _atomic_json(os.path.join(root, RUNS_FILE),
                 {"labels": [dict(lab) for lab in labels], "names": names.run_names(labels)})
    host = jax.device_get(actor_params)
    return [write_one(run_dir, cfg, labels, r, jax.tree_util.tree_map(lambda a, r=r: a[r], host), env_step,
                      None if evals is None else evals[r], keep)
            for r in range(len(labels))]


def _prune(run_dir: str, name: str, keep: int) -> None:
    """Delete run ``name``'s exports older than its newest ``keep``, except its best."""
    have = steps(run_dir, name)
    top = best(run_dir, name)
    spare = {top["env_step"]} if top else set()
    for s in have[:-keep]:
        if s not in spare:
            shutil.rmtree(os.path.join(policies_dir(run_dir), name, str(s)), ignore_errors=True)


def discard_after(run_dir: str, step: int, dest: str) -> List[str]:
    """Move every run's exports newer than env step ``step`` to ``dest/policies/<run name>/``
    (never deletes) and point each run's best.json at its best remaining export (removed if
    none is left); returns the moved exports as ``<run name>/<env_step>``.

    A resume from a checkpoint at ``step`` calls it, so no export outlives the training
    that the resume throws away."""
    root = policies_dir(run_dir)
    if not os.path.isdir(root):
        return []
    moved = []
    for name in sorted(n for n in os.listdir(root) if os.path.isdir(os.path.join(root, n))):
        newer = [s for s in steps(run_dir, name) if s > step]
        for s in newer:
            os.makedirs(os.path.join(dest, SUBDIR, name), exist_ok=True)
            shutil.move(os.path.join(root, name, str(s)), os.path.join(dest, SUBDIR, name, str(s)))
            moved.append(f"{name}/{s}")
        top = best(run_dir, name)
        if newer and top is not None and top["env_step"] > step:
            _repoint_best(run_dir, name)
    return moved


def _repoint_best(run_dir: str, name: str) -> None:
    """Rewrite run ``name``'s best.json from its remaining exports' eval returns (or remove it)."""
    scored = []
    for s in steps(run_dir, name):
        with open(os.path.join(policies_dir(run_dir), name, str(s), META_FILE)) as f:
            ret = json.load(f).get("eval_return")
        if ret is not None:
            scored.append((float(ret), s))
    path = os.path.join(policies_dir(run_dir), name, BEST_FILE)
    if scored:
        ret, s = max(scored, key=lambda x: (x[0], -x[1]))
        _atomic_json(path, {"env_step": int(s), "eval_return": ret})
    else:
        os.remove(path)


def read_runs(run_dir: str) -> Optional[List[dict]]:
    """The run labels of ``policies/runs.json``, or None if there are no exports."""
    path = os.path.join(policies_dir(run_dir), RUNS_FILE)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return list(json.load(f)["labels"])
    except (OSError, ValueError, KeyError, TypeError):
        raise PolicyError(f"{path} is corrupt") from None


def export_name(run_dir: str, labels: Sequence[dict], r: int) -> str:
    """The directory name of run ``r``'s exports: the name ``runs.json`` recorded (a directory
    written under an older naming scheme keeps its names), else :func:`names.run_names`'s."""
    path = os.path.join(policies_dir(run_dir), RUNS_FILE)
    try:
        with open(path) as f:
            stored = json.load(f).get("names")
    except (OSError, ValueError, AttributeError):
        stored = None
    if isinstance(stored, list) and len(stored) == len(labels):
        return str(stored[r])
    return names.run_names(labels)[r]


def resolve_step(run_dir: str, name: str, step) -> int:
    """The env step of export ``step`` of run ``name``: an int, "best" or None (the newest)."""
    have = steps(run_dir, name)
    if not have:
        raise PolicyError(f"{run_dir} has no policy export of run {name} ({SUBDIR}/{name}/)")
    if step is None:
        return have[-1]
    if step == "best":
        top = best(run_dir, name)
        if top is None or top["env_step"] not in have:
            raise PolicyError(f"run {name} in {run_dir} has no best export (no export had an eval return)")
        return int(top["env_step"])
    if int(step) not in have:
        raise PolicyError(f"run {name} in {run_dir} has no policy export at env step {step}; "
                          f"it has {', '.join(map(str, have))}")
    return int(step)


def read(run_dir: str, name: str, step) -> Tuple[dict, dict]:
    """(actor params, metadata) of run ``name``'s export at ``step`` (int, "best" or None), verified."""
    step = resolve_step(run_dir, name, step)
    d = os.path.join(policies_dir(run_dir), name, str(step))
    try:
        with open(os.path.join(d, META_FILE)) as f:
            meta = json.load(f)
        with open(os.path.join(d, PARAMS_FILE), "rb") as f:
            blob = f.read()
    except (OSError, ValueError) as e:
        raise PolicyError(f"policy export {d} is unreadable ({type(e).__name__})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise PolicyError(f"{d} is not a foda_jax policy export (foreign format)")
    if meta.get("version") != FORMAT_VERSION:
        raise PolicyError(f"{d} has format version {meta.get('version')}; this foda_jax reads {FORMAT_VERSION}")
    if hashlib.sha256(blob).hexdigest() != meta.get("sha256"):
        raise PolicyError(f"policy export {d} is corrupt: {PARAMS_FILE} fails its checksum")
    with np.load(io.BytesIO(blob)) as z:
        params = unflatten_params({k: z[k] for k in z.files})
    return params, meta


class Exporter:
    """The training loops' hook: every run's export at each evaluation (``keep`` 0: none).

    ``keep``: exports kept per run besides its best (``--keep-policies``).
    """

    def __init__(self, run_dir: str, cfg, labels: Sequence[dict], keep: int = 3):
        if keep < 0:
            raise ConfigError(f"--keep-policies must be >= 0, got {keep}")
        self.run_dir, self.cfg, self.labels, self.keep = run_dir, cfg, list(labels), int(keep)

    def __call__(self, env_steps: int, actor_params, evals) -> None:
        """Export run-stacked ``actor_params`` at ``env_steps`` with the evaluation's returns [R]."""
        if self.keep:
            write(self.run_dir, self.cfg, self.labels, actor_params, env_steps, evals, self.keep)
