"""The runs of a directory as rows, whichever command wrote it.

:func:`dir_rows` reads, in this order of precedence:

* a suite's results folder (``foda-compare``, ``foda-sensitivity``): its
  per-run CSVs ``<task>/<run>.csv`` (``sac_seed0.csv``, ``foda_eta0-5_seed1.csv``);
* one task folder of a suite: its per-run CSVs ``<run>.csv``;
* a ``foda-train`` run directory: its ``metrics.csv``, the task named by
  ``run_info.json``'s config;
* a multi-host run's directory: its ``hostI-of-H/`` folders
  (:mod:`foda_jax.hostdirs`), each a ``foda-train`` run directory holding its
  slice of the program's runs, read together as one run of one task.

Every row has the per-run CSVs' columns: ``task``, ``variant`` (a train
run's method; :func:`foda_jax.analysis.plot.split_grid_points` then names an
eta0 sweep's points), the run's label (``method``, ``seed``, ``eta0``,
``lfiw_temp``), ``env_steps``, ``eval_return`` and the chunk metrics. Rows
that a resume logged twice keep the later one.
"""
from __future__ import annotations

import glob
import json
import os
from typing import List

from foda_jax import hostdirs

PER_RUN = "*_seed*.csv"
METRICS, RUN_INFO = "metrics.csv", "run_info.json"


def dir_rows(path: str):
    """Every run's rows in directory ``path`` (module docstring) as one DataFrame.

    FileNotFoundError (one line) if ``path`` holds none of these;
    ValueError (one line) for a train run directory whose task is unknown or
    a multi-host run whose hosts trained different tasks.
    """
    import pandas as pd

    files = sorted(glob.glob(os.path.join(path, "*", PER_RUN))) or sorted(glob.glob(os.path.join(path, PER_RUN)))
    if files:
        return pd.concat([pd.read_csv(f) for f in files], ignore_index=True)
    if os.path.isfile(os.path.join(path, METRICS)):
        return train_rows(path)
    hosts = hostdirs.host_dirs(path)
    if hosts:
        return hosts_rows(path, hosts)
    raise FileNotFoundError(f"no per-run CSVs (<task>/<method>_seed<k>.csv), run metrics.csv or hostI-of-H/ "
                            f"folders under {path}")


def run_task(run_dir: str) -> str:
    """The task a ``foda-train`` run directory trained: ``run_info.json``'s config env."""
    path = os.path.join(run_dir, RUN_INFO)
    try:
        with open(path) as f:
            return str(json.load(f)["config"]["env"])
    except FileNotFoundError:
        raise ValueError(f"{run_dir} has {METRICS} but no {RUN_INFO} naming its task") from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path} does not name the run's task (config.env): {str(e).splitlines()[0]}") from None


def train_rows(run_dir: str):
    """The rows of a ``foda-train`` run directory's ``metrics.csv``, with ``task`` and ``variant``
    columns added and the program's ``run`` index dropped; a resume's repeated rows keep the later."""
    import pandas as pd

    task = run_task(run_dir)
    if not os.path.isfile(os.path.join(run_dir, METRICS)):
        raise FileNotFoundError(f"{run_dir} has no {METRICS}: the run has logged no chunk yet")
    try:
        df = pd.read_csv(os.path.join(run_dir, METRICS))
    except pd.errors.EmptyDataError:
        raise ValueError(f"{os.path.join(run_dir, METRICS)} is empty: the run has logged no chunk yet") from None
    df = df.drop_duplicates(subset=["run", "env_steps"], keep="last").sort_values(["run", "env_steps"])
    df.insert(0, "task", task)
    if "variant" not in df:
        df.insert(1, "variant", df["method"])
    return df.drop(columns="run").reset_index(drop=True)


def hosts_rows(run_dir: str, hosts: List[str]):
    """The rows of every host's folder of a multi-host run, host 0's runs first; ValueError (one
    line) if the hosts trained different tasks."""
    import pandas as pd

    frames = [train_rows(h) for h in hosts]
    tasks = {os.path.basename(h): str(df["task"].iloc[0]) for h, df in zip(hosts, frames) if len(df)}
    if len(set(tasks.values())) > 1:
        raise ValueError(f"the hosts of {run_dir} trained different tasks "
                         f"({', '.join(f'{h}: {t}' for h, t in tasks.items())}); they are not one run")
    return pd.concat(frames, ignore_index=True)
