"""Shared test helpers: tiny configs so the suite stays fast on a 2-core CPU.

A persistent XLA compilation cache (in the temp dir, shared with the CLI
subprocesses the tests start) saves recompiling identical programs.

"""
import fcntl
import os
import shutil
import tempfile

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "foda_jax_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
# Tests run short programs: skipping LLVM's expensive passes compiles them
# faster. (Not --xla_backend_optimization_level=0: on XLA CPU it made vmapped
# training go NaN, seen with jax 0.10.2.)
os.environ.setdefault("XLA_FLAGS", "--xla_llvm_disable_expensive_passes=true")

import pytest  # noqa: E402

from foda_jax.config import Config  # noqa: E402


def tiny(**kw) -> Config:
    """A small pendulum config; override any field with kwargs."""
    base = dict(env="pendulum", total_steps=400, warmup_steps=100, hidden=(16, 16), batch_size=16,
                buffer_size=2000, fast_size=200)
    base.update(kw)
    return Config(**base)


@pytest.fixture
def tiny_cfg():
    return tiny


def shared_dir(tmp_path_factory, name: str, build):
    """A directory made once per test session and shared by every xdist worker: ``build(path)``
    fills it; the first worker to ask builds it under a file lock, the others wait and reuse it.
    Tests read it only; one that changes it works on a ``shutil.copytree`` copy."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the session's folder, shared by its workers
    d, done = base / f"shared-{name}", base / f"shared-{name}.done"
    with open(base / f"shared-{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if not done.exists():
                shutil.rmtree(d, ignore_errors=True)
                d.mkdir()
                build(d)
                done.touch()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return d
