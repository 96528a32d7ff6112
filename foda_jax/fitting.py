"""``foda_jax.fit``: train in one call, the way ``python -m foda_jax.train`` does.

It runs the CLI's own driver in this process (checkpoints, evaluations, logs,
policy exports in a run directory; docs/runs.md), so what it makes is an
ordinary run directory that ``--resume``, ``foda-evaluate`` and ``foda-plot``
read, and returns what a notebook wants of it: every run's policy, the
metrics and the summary. The seam between the loop and the caller is
``callback(env_steps, {run name: {metric: value}})``, called wherever the
logs write (each chunk's training metrics; ``eval_return`` at evaluations).
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Dict, Optional, Sequence, Union

from foda_jax.config import ConfigError


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What :func:`fit` made: the run directory, each run's :class:`foda_jax.policy.Policy` by
    run name, the long metrics log (a DataFrame, one row per run and logged env step) and
    ``summary.json`` (final evaluations, wall time, rates)."""

    run_dir: str
    policies: Dict[str, object]
    metrics: object
    summary: dict


def flag_args(options: Dict[str, object]) -> list:
    """CLI flags of keyword options: ``num_envs=16`` -> ``--num-envs=16``, ``precompile=True`` ->
    ``--precompile``, ``flat_adam=False`` -> ``--no-flat-adam``, lists joined by commas."""
    out = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            out.append(flag)
        elif value is False:
            out.append("--no-" + flag[2:])
        elif value is not None:
            text = ",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)
            out.append(f"{flag}={text}")
    return out


def fit(env: str = "pendulum", method: Union[str, Sequence[str]] = "foda", seeds: int = 1,
        steps: Optional[int] = None, run_dir: Optional[str] = None,
        callback: Optional[Callable[[int, dict], None]] = None, progress: bool = False,
        **options) -> FitResult:
    """Train ``method`` (a name or several, one program) x ``seeds`` on ``env`` for ``steps`` env
    steps per run; returns a :class:`FitResult`. ``options`` are the CLI's flags as keywords
    (``num_envs=16``, ``eta0=[5, 10]``, ``preset="small"``, ``--help`` lists them). ``run_dir``
    defaults to the CLI's ``runs/<env>-<methods>-<time>``. Bad input raises a one-line
    ConfigError; a run that cannot finish raises RuntimeError with the CLI's exit code."""
    from foda_jax import cli, load_policy
    from foda_jax.runner.report import names
    from foda_jax.runner.rundir import policy_export

    methods = [method] if isinstance(method, str) else list(method)
    run_dir = run_dir or os.path.join("runs", f"{env}-{'+'.join(methods)}-{time.strftime('%Y%m%d-%H%M%S')}")
    argv = [f"--env={env}", f"--method={','.join(methods)}", f"--num-seeds={seeds}", f"--run-dir={run_dir}"]
    argv += ([] if steps is None else [f"--steps={steps}"]) + ([] if progress else ["--no-progress"])
    rc = cli.main(argv + flag_args(options), callback=callback)
    if rc == cli.EXIT_BAD_INPUT:
        raise ConfigError(f"foda_jax.fit: bad input (the line above; flags {' '.join(argv + flag_args(options))})")
    if rc != cli.EXIT_OK:
        raise RuntimeError(f"foda_jax.fit: training stopped with exit code {rc} (docs/runs.md); {run_dir} holds "
                           "what it saved")
    import pandas as pd

    labels = policy_export.read_runs(run_dir) or []
    policies = {n: load_policy(run_dir, run=r) for r, n in enumerate(names.run_names(labels))}
    with open(os.path.join(run_dir, "summary.json")) as f:
        summary = json.load(f)
    return FitResult(run_dir, policies, pd.read_csv(os.path.join(run_dir, "metrics.csv")), summary)
