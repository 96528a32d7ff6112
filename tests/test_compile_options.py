"""Layout.concurrent_kernels: the XLA option it sets, that the option reaches XLA through every
jit the programs use, and that it changes no bit off a GPU."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import bench
from experiments.diagnostics import schedule_check
from foda_jax import layout as agent_mod
from foda_jax.agent import build, compiler_options
from foda_jax.layout import Layout, resolve
from foda_jax.config import hyper_for
from foda_jax.runner import sharding
from foda_jax.runner.programs import Programs
from tests.conftest import tiny

BOGUS = ("xla_gpu_command_buffer_scheduling_mode", "NOT_A_MODE")


def test_options_follow_the_field_and_the_backend(monkeypatch):
    assert compiler_options(Layout(concurrent_kernels=False)) is None
    assert compiler_options(Layout(concurrent_kernels=True)) == {
        "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT"}
    assert resolve(Layout(concurrent_kernels=None)).concurrent_kernels is False  # the CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert resolve(Layout(concurrent_kernels=None)).concurrent_kernels is True


@pytest.mark.parametrize("mesh", [False, True])
def test_the_option_reaches_xla_through_the_programs(monkeypatch, mesh):
    """With the option's value replaced by one XLA rejects, compiling a program fails: the
    programs pass it on (with the field off they pass nothing, and compile)."""
    ag = build(tiny(), layout=Layout(concurrent_kernels=True))
    m = sharding.run_mesh(1) if mesh else None
    f = Programs(ag, mesh=m)._jit(lambda x: x * 2.0)
    x = jnp.ones((1, 3))
    np.testing.assert_array_equal(f(x), 2.0 * np.ones((1, 3)))  # the real option: accepted on a CPU
    monkeypatch.setattr(agent_mod, "SCHEDULING_OPTION", BOGUS)
    with pytest.raises(Exception, match="NOT_A_MODE"):
        Programs(ag, mesh=m)._jit(lambda x: x * 3.0)(x)
    off = build(tiny(), layout=Layout(concurrent_kernels=False))
    np.testing.assert_array_equal(Programs(off, mesh=m)._jit(lambda x: x * 3.0)(x), 3.0 * np.ones((1, 3)))


def test_the_notebook_update_compiles_with_the_option(monkeypatch):
    from foda_jax import train

    monkeypatch.setattr(agent_mod, "SCHEDULING_OPTION", BOGUS)
    init, _ = train.make_update(tiny(), layout=Layout(concurrent_kernels=True))
    with pytest.raises(Exception, match="NOT_A_MODE"):
        init(jax.random.PRNGKey(0), hyper_for("sac"))


def test_the_benchmark_learner_compiles_with_the_option(monkeypatch):
    monkeypatch.setattr(agent_mod, "SCHEDULING_OPTION", BOGUS)
    cfg = bench.learner_config("sac", (8, 8), bench.QUICK, 256)
    init, run = bench.learner_programs(build(cfg, bench.synthetic_spec(), Layout(concurrent_kernels=True)), 2, seeds=1)
    with pytest.raises(Exception, match="NOT_A_MODE"):
        run(init(jax.random.split(jax.random.PRNGKey(0), 1)))


def test_both_modes_compute_the_same_bits_on_a_cpu():
    sz = dataclasses.replace(bench.QUICK, e2e_hidden=(8, 8), seed_buffer=256, seed_updates_per_call=4)
    rows = {name: schedule_check.check_mode("foda", 2, on, sz, repeats=1, calls=2)
            for name, on in schedule_check.MODES.items()}
    assert all(r["rate"] > 0 for r in rows.values())
    text = schedule_check.report(rows, "foda", 2)
    assert "the two modes agree bit for bit: yes" in text and "concurrent / serial" in text
    assert text.count("repeats itself bit for bit: yes") == 2
    # the report sees a one-bit change of one leaf
    first = rows["concurrent"]["finals"][0]
    bumped = jax.tree_util.tree_map(np.array, first)  # writable host copies
    leaf = jax.tree_util.tree_leaves(bumped.actor.params)[0]
    leaf.reshape(-1)[0] = np.nextafter(leaf.reshape(-1)[0], np.float32(np.inf))
    rows["concurrent"]["finals"][0] = bumped
    text = schedule_check.report(rows, "foda", 2)
    assert "the two modes agree bit for bit: no (1 leaves" in text and "concurrent repeats itself bit for bit: no" in text
