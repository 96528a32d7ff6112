"""TensorBoard logs: one sub-directory per run, tags grouped by what they measure.

``RUN_DIR/tb/<run name>/`` (names from :func:`foda_jax.runner.report.names.run_names`,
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
(:func:`foda_jax.runner.report.records.run_record`: its method, seed, the Hyper
fields its method reads, its learners and the shared Config fields) as
TensorBoard hparams (for the HPARAMS tab) and as text (``config``). The events are
tensorboardX's protos, written by :class:`EventFile` in the calling thread (not by
tensorboardX's SummaryWriter, whose background writer thread dies silently of a failed write
and then blocks the next write for good): a write that fails (disk full, file-size limit)
raises at once, as a :class:`foda_jax.runner.rundir.failures.MachineError` (exit 4). Without
tensorboardX :class:`RunWriters` logs nothing and says so once.
"""
from __future__ import annotations

import itertools
import json
import os
import socket
import time
from typing import Callable, Dict, Mapping, Optional, Sequence

import numpy as np

from foda_jax.runner.report import names, records
from foda_jax.runner.rundir import failures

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
    """A run's record (:func:`foda_jax.runner.report.records.run_record`) as TensorBoard hparams."""
    return {k: _hparam(v) for k, v in record.items()}


class RunWriters:
    """One tensorboardX SummaryWriter per run under ``RUN_DIR/tb/<run name>/``.

    ``config``: the program's Config as a dict (:func:`foda_jax.runner.rundir.runinfo.config_dict`);
    each run's record built from it and its label is written as hparams and text. ``say`` prints the
    one-line note when tensorboardX is missing (then every method is a no-op).
    """

    def __init__(self, run_dir: str, labels: Sequence[Mapping[str, object]],
                 config: Optional[Mapping[str, object]] = None, say: Callable[[str], None] = print):
        self.names = names.run_names(labels)
        try:
            from tensorboardX import summary
        except ImportError:
            say(MISSING_NOTE)
            self.writers = None
            return
        root = os.path.join(run_dir, SUBDIR)
        ckpts = os.path.join(run_dir, "checkpoints")  # a failed write names what a resume has
        self.writers = [EventFile(os.path.join(root, n), ckpts) for n in self.names]
        for w, rec in zip(self.writers, records.run_records(config, labels)):
            for s in summary.hparams(hparams_of(rec), {tag("eval_return"): 0.0}):  # the HPARAMS tab
                w.add(s, 0)
            w.add(summary.text("config", "```\n" + json.dumps(rec, indent=1, default=str) + "\n```"), 0)
            w.flush()

    @property
    def enabled(self) -> bool:
        """Whether events are written."""
        return self.writers is not None

    def scalars(self, env_steps: int, per_run: Mapping[str, Sequence[float]]) -> None:
        """Write metric -> [R] values (finite ones) at ``env_steps``, each under its group's tag."""
        if self.writers is None:
            return
        from tensorboardX.summary import scalar

        for name, values in per_run.items():
            for w, v in zip(self.writers, np.asarray(values, float).reshape(-1)):
                if np.isfinite(v):
                    w.add(scalar(tag(name), float(v)), env_steps)
        for w in self.writers:
            w.flush()

    def speed(self, env_steps: int, values: Mapping[str, float]) -> None:
        """Write program-wide ``speed/`` values (all runs at once) into every run's events."""
        if self.writers is None:
            return
        self.scalars(env_steps, {k: [v] * len(self.writers) for k, v in values.items()})

    def close(self) -> None:
        """Close every events file, also after one fails (then its error is raised)."""
        errors = []
        for w in self.writers or ():
            try:
                w.close()
            except Exception as e:  # a MachineError, or an unclassified OSError
                errors.append(e)
        if errors:
            raise errors[0]


_FILE_NUMBER = itertools.count()


def event_file_name() -> str:
    """A new events file's name: ``events.out.tfevents.<time>.<host>.<pid>.<n>`` (TensorBoard reads
    every file whose name holds ``tfevents``; pid and n keep two writers of one directory apart)."""
    return f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}.{next(_FILE_NUMBER)}"


def tfrecord(data: bytes) -> bytes:
    """``data`` framed as one TFRecord: length, its masked CRC32C, the data, its masked CRC32C."""
    import struct

    from tensorboardX.record_writer import masked_crc32c

    head = struct.pack("<Q", len(data))
    return head + struct.pack("<I", masked_crc32c(head)) + data + struct.pack("<I", masked_crc32c(data))


class EventFile:
    """One TensorBoard events file, written synchronously by the calling thread.

    :meth:`add` queues a Summary proto as an event at a step; :meth:`flush`
    writes the queued events (unbuffered, so the bytes are in the file when it
    returns). A failed write raises :func:`foda_jax.runner.rundir.failures.classify`'s
    MachineError naming the file (an unclassified OSError as it is); the file is
    then broken: later calls write nothing and :meth:`close` does not raise.
    """

    def __init__(self, logdir: str, checkpoint_dir: Optional[str] = None):
        from tensorboardX.proto import event_pb2

        self._event = event_pb2.Event
        self.path, self.checkpoint_dir = os.path.join(logdir, event_file_name()), checkpoint_dir
        self._pending, self._file, self.broken = [], None, False
        self._guarded(lambda: os.makedirs(logdir, exist_ok=True))
        self._file = self._guarded(lambda: open(self.path, "xb", buffering=0))
        self._pending.append(tfrecord(self._event(wall_time=time.time(), file_version="brain.Event:2")
                                    .SerializeToString()))
        self.flush()

    def add(self, summary, step: int) -> None:
        """Queue ``summary`` (a tensorboardX Summary proto) as an event at ``step``, now."""
        if not self.broken:
            event = self._event(summary=summary, step=int(step), wall_time=time.time())
            self._pending.append(tfrecord(event.SerializeToString()))

    def flush(self) -> None:
        """Write every queued event to the file (MachineError, exit 4, if the machine refuses)."""
        if self.broken or not self._pending:
            return
        data, self._pending = memoryview(b"".join(self._pending)), []
        while data:
            data = data[self._guarded(lambda: self._file.write(data)):]

    def close(self) -> None:
        """Write what is queued (unless broken) and close the file."""
        try:
            self.flush()
        finally:
            if self._file is not None:
                self._file.close()
                self._file = None

    def _guarded(self, write: Callable[[], object]):
        """``write()``; an OSError breaks the file and is raised as one line naming it."""
        try:
            return write()
        except OSError as e:
            self.broken, self._pending = True, []
            machine = failures.classify(e, f"writing TensorBoard events {self.path}", self.checkpoint_dir)
            if machine is None:
                raise
            raise machine from None
