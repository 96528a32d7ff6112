"""How a run's programs are compiled, with the same maths: the frozen :class:`Layout`.

A :class:`foda_jax.config.Config` says what a run computes (its identity);
a ``Layout`` says how the compiled programs lay that computation out in
kernels. Every field is maths-preserving: another value gives the same
updates (to float rounding at most). A field left ``None`` is decided by the
backend, once, in :func:`resolve` (from the field's ``backend`` metadata).
The resolved layout is recorded in ``run_info.json`` and in every
checkpoint; a resume takes it from the saved run, as each field's
``resume`` metadata says:

* ``"kept"``: the saved value; a flag that would change it is refused (its
  float rounding differs, so the run would not continue bit for bit);
* ``"free"``: the flag's value, else the saved one (it changes no bit of
  the state);
* ``"again"``: the flag's value, else decided again for the backend the run
  resumes on (it changes no bit of the state, and concerns one backend).
"""
from __future__ import annotations

import dataclasses
from typing import Optional

from foda_jax.errors import ConfigError

TRAIN_METRICS = ("mean", "last")  # Layout.train_metrics
RESUME_RULES = ("kept", "free", "again")
# the XLA option Layout.concurrent_kernels sets, and its value
SCHEDULING_OPTION = ("xla_gpu_command_buffer_scheduling_mode", "CONCURRENT")


def _knob(default, resume: str, backend: Optional[dict] = None):
    """A Layout field: its default, its resume rule (:data:`RESUME_RULES`) and, for a field the
    backend may decide, ``backend``: JAX backend name -> value, ``"*"`` for any other."""
    return dataclasses.field(default=default, metadata={"resume": resume, "backend": backend})


@dataclasses.dataclass(frozen=True)
class Layout:
    """How a run is compiled (hashable; never mutated). ``None``: decided by :func:`resolve`."""

    # Adam over each network's parameters raveled into one vector (optax.flatten): the same
    # elementwise maths (values agree to float rounding), fewer kernels; on on a GPU.
    flat_adam: Optional[bool] = _knob(False, "kept", {"gpu": True, "*": False})
    # XLA's GPU command buffers in CONCURRENT mode (xla_gpu_command_buffer_scheduling_mode):
    # independent kernels of an update run side by side inside its CUDA graph. The same
    # kernels and maths; no effect off a GPU; on on a GPU.
    concurrent_kernels: Optional[bool] = _knob(False, "again", {"gpu": True, "*": False})
    # A program of several methods steps each group of runs that share a set of auxiliary
    # networks with those learners only (foda_jax.runner.groups: sac | lfiw, remert | foda),
    # instead of every run training the union's. Each run's updates are the union program's
    # (to float rounding); a learner a run does not use stays untrained. On on a CPU.
    group_runs: Optional[bool] = _knob(False, "kept", {"cpu": True, "*": False})
    # the training metrics of an iteration of several updates: "mean" over its updates, or
    # those of its "last" update only (the others' metric reductions are then dead code:
    # fewer kernels). The new state is the same either way; the non-finite check then reads
    # the last update's losses and weights.
    train_metrics: str = _knob("mean", "free")

    def validate(self) -> "Layout":
        """Raise ConfigError (one line) naming the first bad field."""

        if self.train_metrics not in TRAIN_METRICS:
            raise ConfigError(f"train_metrics must be one of {', '.join(TRAIN_METRICS)}, "
                              f"got {self.train_metrics!r}")
        return self


FIELDS = tuple(f.name for f in dataclasses.fields(Layout))


def rule(name: str) -> str:
    """The resume rule of Layout field ``name`` (:data:`RESUME_RULES`)."""
    return next(f.metadata["resume"] for f in dataclasses.fields(Layout) if f.name == name)


def resolve(layout: Optional[Layout] = None, like: Optional[Layout] = None,
            backend: Optional[str] = None) -> Layout:
    """``layout`` (default ``Layout()``) with every ``None`` field decided: as in ``like`` where it
    holds a value (a saved run's), else by ``backend`` (default: JAX's default backend)."""
    layout = Layout() if layout is None else layout
    decided = {}
    for f in dataclasses.fields(Layout):
        if getattr(layout, f.name) is not None:
            continue
        saved = getattr(like, f.name) if like is not None else None
        if saved is None:
            if backend is None:
                import jax

                backend = jax.default_backend()
            by = f.metadata["backend"] or {"*": f.default}
            saved = by.get(backend, by["*"])
        decided[f.name] = saved
    return (dataclasses.replace(layout, **decided) if decided else layout).validate()


def resumed(saved: Layout, given: dict) -> Layout:
    """The layout a resume runs with: ``saved`` changed by the flags ``given`` (field -> value,
    None: not given) as each field's resume rule says; ConfigError (one line) for a flag that
    would change a ``"kept"`` field."""

    out = {}
    for name in FIELDS:
        value, was = given.get(name), getattr(saved, name)
        kind = rule(name)
        if kind == "kept":
            if value is not None and was is not None and value != was:
                flag = name.replace("_", "-")
                flag = f"--{'' if value else 'no-'}{flag}" if isinstance(value, bool) else f"--{flag} {value}"
                raise ConfigError(f"--resume: cannot change {name} ({flag}; saved {was!r}, given {value!r}): its "
                                  f"float rounding differs, so the run would not continue bit for bit (docs/runs.md)")
            out[name] = was if was is not None else value
        else:
            out[name] = value if value is not None or kind == "again" else was
    return resolve(Layout(**out))


def compiler_options(layout: Layout) -> Optional[dict]:
    """The XLA compile options of ``layout``'s programs (``jax.jit(..., compiler_options=...)``):
    the concurrent command-buffer mode if ``layout.concurrent_kernels``, else None (XLA's default)."""
    return dict([SCHEDULING_OPTION]) if layout.concurrent_kernels else None


def to_dict(layout: Layout) -> dict:
    """A Layout as a JSON-ready dict."""
    return dataclasses.asdict(layout)


def from_dict(d: Optional[dict]) -> Layout:
    """The Layout of a saved dict: its known fields (a saved Config dict of an older foda_jax held
    them among its own); a missing field is None (decided again by :func:`resolve`)."""
    d = d or {}
    return Layout(**{name: d.get(name) for name in FIELDS})


def from_meta(meta: dict) -> Layout:
    """The saved Layout of checkpoint or run_info metadata: its ``layout``, else the layout fields
    of its ``config`` (an older foda_jax's)."""
    return from_dict(meta.get("layout") if isinstance(meta.get("layout"), dict) else meta.get("config"))
