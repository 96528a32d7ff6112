"""TensorBoard logs: one sub-directory per run, tags grouped by what they measure.

``RUN_DIR/tb/<run name>/`` (names from :func:`foda_jax.runner.names.run_names`,
e.g. ``tb/sac_seed0/``, ``tb/foda_seed0/``, ``tb/foda_eta0-5_seed0/``) holds one run's events,
so TensorBoard lists SAC and FoDA runs of one program apart. Tags:

* ``eval/``    eval_return, eval_success;
* ``losses/``  critic, actor, temperature, discriminator, value and error-net losses;
* ``weights/`` the critic weights and their diagnostics: w_mean/std/max, ess,
  omega's discriminator accuracy, FoDA's eta, delta and factor f statistics
  (f_q10, f_median, f_q90, f_below1, f_min, delta_neg, f_t_corr);
* ``train/``   train_return, train_success, reward, episodes, alpha, entropy, q_mean;
* ``speed/``   env-steps/s over all runs and the chunk / eval / save seconds.

Each run's directory also holds the run's own record
(:func:`foda_jax.runner.records.run_record`: its method, seed, the Hyper
fields its method reads, its learners and the shared Config fields) as
TensorBoard hparams (for the HPARAMS tab) and as text (``config``). The writer is
tensorboardX; without it :class:`RunWriters` logs nothing and says so once.
"""
from __future__ import annotations

import json
import os
from typing import Callable, Dict, Mapping, Optional, Sequence

import numpy as np

from foda_jax.runner import names, records

SUBDIR = "tb"
GROUPS = {
    "eval": ("eval_return", "eval_success"),
    "losses": ("critic_loss", "actor_loss", "alpha_loss", "disc_loss", "v_loss", "err_loss"),
    "weights": ("w_mean", "w_std", "w_max", "ess", "disc_acc", "eta", "delta_mean", "delta_neg", "f_min",
                "f_q10", "f_median", "f_q90", "f_below1", "f_t_corr"),
    "train": ("train_return", "train_success", "reward", "episodes", "alpha", "entropy", "q_mean"),
    "speed": ("env_steps_per_s", "chunk_s", "eval_s", "save_s"),
}
_GROUP_OF = {name: group for group, members in GROUPS.items() for name in members}
MISSING_NOTE = "note: tensorboardX is not installed, so no TensorBoard logs are written (pip install tensorboardX)"


def tag(name: str) -> str:
    """The TensorBoard tag of metric ``name``: ``"losses/critic_loss"`` (unknown names: ``"other/<name>"``)."""
    return f"{_GROUP_OF.get(name, 'other')}/{name}"


def _hparam(v):
    """A label or Config value as an hparams value (bool, int, float or str)."""
    if isinstance(v, (bool, int, float, str)):
        return v
    return json.dumps(v, default=str) if v is not None else "None"


def hparams_of(record: Mapping[str, object]) -> Dict[str, object]:
    """A run's record (:func:`foda_jax.runner.records.run_record`) as TensorBoard hparams."""
    return {k: _hparam(v) for k, v in record.items()}


class RunWriters:
    """One tensorboardX SummaryWriter per run under ``RUN_DIR/tb/<run name>/``.

    ``config``: the program's Config as a dict (:func:`foda_jax.runner.runinfo.config_dict`);
    each run's record built from it and its label is written as hparams and text. ``say`` prints the
    one-line note when tensorboardX is missing (then every method is a no-op).
    """

    def __init__(self, run_dir: str, labels: Sequence[Mapping[str, object]],
                 config: Optional[Mapping[str, object]] = None, say: Callable[[str], None] = print):
        self.names = names.run_names(labels)
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            say(MISSING_NOTE)
            self.writers = None
            return
        root = os.path.join(run_dir, SUBDIR)
        self.writers = [SummaryWriter(os.path.join(root, n)) for n in self.names]
        for w, rec in zip(self.writers, records.run_records(config, labels)):
            _write_hparams(w, hparams_of(rec))
            w.add_text("config", "```\n" + json.dumps(rec, indent=1, default=str) + "\n```", 0)

    @property
    def enabled(self) -> bool:
        """Whether events are written."""
        return self.writers is not None

    def scalars(self, env_steps: int, per_run: Mapping[str, Sequence[float]]) -> None:
        """Write metric -> [R] values (finite ones) at ``env_steps``, each under its group's tag."""
        if self.writers is None:
            return
        for name, values in per_run.items():
            for w, v in zip(self.writers, np.asarray(values, float).reshape(-1)):
                if np.isfinite(v):
                    w.add_scalar(tag(name), float(v), env_steps)

    def speed(self, env_steps: int, values: Mapping[str, float]) -> None:
        """Write program-wide ``speed/`` values (all runs at once) into every run's events."""
        if self.writers is None:
            return
        self.scalars(env_steps, {k: [v] * len(self.writers) for k, v in values.items()})

    def close(self) -> None:
        """Flush and close every writer."""
        for w in self.writers or ():
            w.close()


def _write_hparams(writer, hparams: Dict[str, object]) -> None:
    """The run's hparams record (HPARAMS tab; its metric is ``eval/eval_return``) in ``writer``'s events."""
    from tensorboardX.summary import hparams as hparams_summary

    for summary in hparams_summary(hparams, {tag("eval_return"): 0.0}):
        writer.file_writer.add_summary(summary)
