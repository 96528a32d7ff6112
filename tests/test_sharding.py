"""Run-axis sharding over devices and hosts (foda_jax.runner.sharding, docs/scaling.md).

The device checks need several devices, which on CPU means
``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before JAX starts, so
they run in a subprocess: this file executed as a script (``_child``). It
trains 8 runs (sac and foda x 4 seeds, one program) for 200 env steps in two
100-step chunks, on 1 device (``Programs`` without a mesh) and on 4 devices
(``Programs`` on a 4-device mesh), and reports one JSON line that the test asserts on:

* every output leaf stays split over the 4 devices (2 runs each) and the
  compiled chunk has no cross-device collective;
* 4 devices give the 1-device results to float tolerance (not bit-exact:
  each device runs the vmapped program at batch 2 instead of 8, and XLA
  picks differently vectorised / blocked kernels for the two shapes, so
  float rounding differs in the last bits; integer state is identical);
* the state after chunk 1 on 4 devices, gathered with ``unshard`` and saved
  to / loaded from a .npz, resumes on 1 device and continues like the
  1-device run (and bit-identically to what the 4-device run does with that
  saved state when it is put back on 4 devices);
* the scan loop with the sharded programs (the --devices wiring) reproduces the
  manual sharded chunks bit for bit.

The subprocess does not use ``--xla_backend_optimization_level=0`` (set by
conftest.py for the rest of the suite): on jax 0.10.2 CPU that level makes
vmapped runs of this config go NaN (finite losses, NaN actor gradients),
which the default and level 1 do not.

Set FODA_JAX_TEST_MULTIHOST=1 to also run two hosts (2 CPU devices each), as
independent processes and through ``jax.distributed``, and check that each
trains its own contiguous slice of the runs as one process would.
"""
from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHILD_XLA_FLAGS = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"
METHODS, SEEDS, CHUNK, EVAL_EPISODES = ("sac", "foda"), 4, 100, 2
# Cross-device HLO ops; a run-sharded program must contain none of them.
COLLECTIVE_OPS = ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "ragged-all-to-all",
                  "collective-permute", "collective-broadcast")
_COLLECTIVE_RE = re.compile(r"\b(" + "|".join(re.escape(op) for op in COLLECTIVE_OPS) + r")(-start)?\(")


def collectives(compiled_text: str) -> dict:
    """Count of every cross-device collective op in an HLO text (empty: runs stay independent)."""
    out: dict = {}
    for m in _COLLECTIVE_RE.finditer(compiled_text):
        out[m.group(1)] = out.get(m.group(1), 0) + 1
    return out


# --- in-process checks (one device) -----------------------------------------------
def test_parse_devices():
    from foda_jax.runner.sharding import parse_devices

    assert parse_devices("all") is None and parse_devices(None) is None
    assert parse_devices("3") == 3 and parse_devices(2) == 2
    for bad in ("0", "-1", "two", "1.5"):
        with pytest.raises(ValueError, match="--devices must be"):
            parse_devices(bad)


def test_one_device_resolution_and_errors():
    import jax

    from foda_jax.runner import sharding

    assert len(sharding.resolve_devices("all", 7)) == 1 == len(sharding.resolve_devices(1, 6))
    with pytest.raises(ValueError, match="more devices than this host has"):
        sharding.resolve_devices(jax.local_device_count() + 1, 8)
    msg = str(sharding.divisibility_error(8, 3))
    assert "\n" not in msg and msg.startswith("8 runs do not divide over 3 devices") and "1, 2, 4, 8" in msg
    with pytest.raises(ValueError, match="leading run axis"):
        sharding.shard_runs({"x": np.float32(1.0)}, sharding.run_mesh(1))


def test_host_slices_cover_runs_contiguously(monkeypatch):
    from foda_jax.runner import sharding

    for key in ("JAX_PROCESS_ID", "JAX_NUM_PROCESSES"):
        monkeypatch.delenv(key, raising=False)
    slices = [sharding.host_slice(12, i, 3) for i in range(3)]
    assert [(s.start, s.stop) for s in slices] == [(0, 4), (4, 8), (8, 12)]
    assert sharding.host_run_dir("runs/x", slices[2]) == os.path.join("runs/x", "host2-of-3")
    assert sharding.host_run_dir("runs/x") == "runs/x" and sharding.host_index_count() == (0, 1)  # alone
    env = {"JAX_PROCESS_ID": "2", "JAX_NUM_PROCESSES": "3"}
    assert sharding.host_index_count(env) == (2, 3)
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    monkeypatch.setenv("JAX_NUM_PROCESSES", "3")
    assert sharding.host_slice(12) == slices[1] and sharding.host_run_dir("r") == os.path.join("r", "host1-of-3")
    with pytest.raises(ValueError, match="must be in"):
        sharding.host_index_count({"JAX_PROCESS_ID": "3", "JAX_NUM_PROCESSES": "3"})
    with pytest.raises(ValueError, match="12 runs do not divide over 5 hosts"):
        sharding.host_slice(12, 0, 5)


def test_host_spec_takes_its_runs():
    import jax
    import jax.numpy as jnp

    from conftest import tiny
    from foda_jax.config import hyper_for
    from foda_jax.runner import sharding
    from foda_jax.runner.spec import RunSpec, stack_hypers

    labels = [{"method": m, "seed": s} for m in ("sac", "foda") for s in range(2)]
    hypers = stack_hypers([hyper_for(lab["method"]) for lab in labels])
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(4))
    spec = RunSpec(tiny(), labels, hypers, keys)
    assert sharding.host_spec(spec) is spec
    part = sharding.host_spec(spec, sharding.host_slice(4, 1, 2))
    assert part.labels == labels[2:] and part.num_runs == 2
    np.testing.assert_array_equal(part.keys, keys[2:])
    np.testing.assert_array_equal(part.hypers.inv_eta0, hypers.inv_eta0[2:])


def test_collectives_parser():
    text = ("%a = f32[2] add(f32[2] %x, f32[2] %y)\n%all-reduce.1 = f32[] all-reduce(f32[] %z)\n"
            "%ag = f32[8] all-gather-start(f32[2] %p)\n%cp = f32[2] collective-permute(f32[2] %q)")
    assert collectives(text) == {"all-reduce": 1, "all-gather": 1, "collective-permute": 1}
    assert collectives("%all-reduce-done.2 = f32[] all-reduce-done(%s)\nfusion(f32[2] %all)") == {}


# --- four devices, in a subprocess ---------------------------------------------------
def _child_env(devices: int, **extra) -> dict:
    """The subprocess environment: CPU with ``devices`` host devices; the XLA cache passed through."""
    env = dict(os.environ)
    env.update(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} {CHILD_XLA_FLAGS}",
               JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([ROOT, env.get("PYTHONPATH", "")]), **extra)
    return env


def _result(proc) -> dict:
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-4000:]
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, out[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_four_devices_match_one_and_resume_on_one(tmp_path):
    t0 = time.time()
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "child", str(tmp_path)], cwd=ROOT,
                          env=_child_env(4), capture_output=True, text=True, timeout=600)
    r = _result(proc)
    assert r["devices"] == 4 and r["nonfinite"] == [0] * 8, r
    assert r["collectives"] == {}, f"chunk program has cross-device ops: {r['collectives']}"
    assert r["all_sharded"] and r["shard_rows"] == [2], r
    assert r["bad_devices_error"].startswith("8 runs do not divide over 3 devices"), r
    assert r["all_picks"] == {"8": 4, "6": 3, "5": 1}, r
    for name in ("sharded_vs_one", "resumed_vs_one", "resumed_vs_sharded"):
        assert r[name]["ints_equal"], (name, r[name])
        assert r[name]["max_rel"] < 1e-3, (name, r[name])
    assert r["eval_max_abs"] < 0.5, r
    assert r["npz_roundtrip_exact"] and r["resharded_back_exact"] and r["loop_exact"], r
    pre = r["precompile"]  # compiled ahead on the mesh: the same programs, no second compile
    assert pre["same_state"] and pre["compiles"]["True"] == pre["compiles"]["False"] > 0, pre
    print(f"child: {r['wall_s']:.1f}s (test {time.time() - t0:.1f}s); diffs {r['sharded_vs_one']}")


def test_host_loop_on_four_devices_matches_one(tmp_path):
    """The host loop (pendulum behind the host-env interface, 8 runs) on 4 devices == on 1, no collectives."""
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "hostloop", str(tmp_path)], cwd=ROOT,
                          env=_child_env(4), capture_output=True, text=True, timeout=600)
    r = _result(proc)
    assert r["collectives"] == {}, f"host step program has cross-device ops: {r['collectives']}"
    assert r["shard_devices"] == 4 and r["metrics_rows"] == [2 * 8, 2 * 8], r
    assert r["four_vs_one"]["ints_equal"] and r["four_vs_one"]["max_rel"] < 1e-3, r


@pytest.mark.skipif(os.environ.get("FODA_JAX_TEST_MULTIHOST") != "1",
                    reason="set FODA_JAX_TEST_MULTIHOST=1 (two processes of 2 CPU devices each)")
@pytest.mark.parametrize("mode", ["independent", "distributed"])
def test_two_hosts_own_contiguous_runs(tmp_path, mode):
    """Two hosts (independent processes, or jax.distributed) each train their half of the runs."""
    extra = {"JAX_NUM_PROCESSES": "2"}
    if mode == "distributed":
        with socket.socket() as s:
            s.bind(("localhost", 0))
            extra["JAX_COORDINATOR_ADDRESS"] = f"localhost:{s.getsockname()[1]}"
    procs = [subprocess.Popen([sys.executable, os.path.abspath(__file__), "host", str(tmp_path)], cwd=ROOT,
                              env=_child_env(2, JAX_PROCESS_ID=str(i), **extra),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        results.append(_result(subprocess.CompletedProcess(p.args, p.returncode, out, err)))
    assert [(r["start"], r["stop"]) for r in results] == [(0, 4), (4, 8)]
    assert all(r["local_devices"] == 2 and r["collectives"] == {} for r in results)
    assert all(r["global_devices"] == (4 if mode == "distributed" else 2) for r in results)
    assert [r["run_dir"] for r in results] == [os.path.join(str(tmp_path), f"host{i}-of-2") for i in range(2)]
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), "host", str(tmp_path)], cwd=ROOT,
                          env=_child_env(1), capture_output=True, text=True, timeout=600)
    ref = _result(proc)  # all 8 runs in one process on one device
    assert (ref["start"], ref["stop"], ref["run_dir"]) == (0, 8, str(tmp_path))
    np.testing.assert_allclose(np.concatenate([r["actor_sum"] for r in results]), ref["actor_sum"], rtol=1e-4)


# --- the subprocess side ---------------------------------------------------------------
def _options(**kw):
    """The run options of this file's loop runs: chunks of CHUNK env steps, an evaluation each."""
    from foda_jax.runner.options import RunOptions

    return RunOptions(chunk_steps=CHUNK, eval_episodes=EVAL_EPISODES, eval_every=CHUNK, progress=False, **kw)


def _setup():
    """The shared tiny config: 8 runs = (sac, foda) x 4 seeds in one program."""
    import jax
    import jax.numpy as jnp

    from foda_jax.agent import build
    from foda_jax.config import LEARNERS, Config, hyper_for
    from foda_jax.runner.spec import RunSpec, stack_hypers

    cfg = Config(env="pendulum", method="foda", learners=LEARNERS["foda"], total_steps=2 * CHUNK,
                 warmup_steps=50, hidden=(16, 16), batch_size=16, buffer_size=2000, fast_size=200)
    labels = [{"method": m, "seed": s} for m in METHODS for s in range(SEEDS)]
    hypers = stack_hypers([hyper_for(lab["method"]) for lab in labels])
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray([lab["seed"] for lab in labels]))
    return build(cfg), RunSpec(cfg, labels, hypers, keys)


def _compare(a, b) -> dict:
    """Largest relative float difference (nan-aware) and whether integer/bool leaves are identical."""
    import jax

    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    rel, ints = 0.0, True
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype.kind == "f":
            ok = np.isfinite(x) & np.isfinite(y)
            assert np.array_equal(np.isnan(x), np.isnan(y))
            d = np.abs(x[ok].astype(np.float64) - y[ok]) / (1.0 + np.abs(y[ok]))
            rel = max(rel, float(d.max()) if d.size else 0.0)
        else:
            ints = ints and np.array_equal(x, y)
    return {"max_rel": rel, "ints_equal": bool(ints)}


def _exact(a, b) -> bool:
    import jax

    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def _npz_roundtrip(tree, path: str):
    """Save a host tree's leaves to .npz and rebuild the tree from the file (a stand-in checkpoint)."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    np.savez(path, *leaves)
    with np.load(path) as f:
        return jax.tree_util.tree_unflatten(treedef, [f[f"arr_{i}"] for i in range(len(leaves))])


def _sharding_facts(tree, progs) -> dict:
    """Whether every leaf has the run sharding, and the set of per-device leading sizes."""
    import jax

    leaves = jax.tree_util.tree_leaves(tree)
    from foda_jax.runner import sharding

    ok = all(x.sharding.is_equivalent_to(sharding.run_sharding(progs.mesh), x.ndim) and
             len({s.device for s in x.addressable_shards}) == progs.num_devices for x in leaves)
    rows = sorted({s.data.shape[0] for x in leaves for s in x.addressable_shards})
    return {"all_sharded": bool(ok), "shard_rows": rows}


def _child(tmp: str) -> dict:
    """4 devices vs 1, resume on 1 from a 4-device save, the scan loop; returns the facts."""
    import jax

    from foda_jax.runner import sharding
    from foda_jax.runner.programs import Programs

    ag, spec = _setup()
    one = Programs(ag, CHUNK, EVAL_EPISODES)
    s1a, _ = one.chunk(one.init(spec.keys, spec.hypers))
    s1b, _ = one.chunk(s1a)
    four = Programs(ag, CHUNK, EVAL_EPISODES, sharding.run_mesh(sharding.resolve_devices(4, spec.num_runs)))
    s4 = four.init(spec.keys, spec.hypers)
    hlo = four.chunk.lower(s4).compile().as_text()
    s4a, m4a = four.chunk(s4)
    facts = _sharding_facts((s4a, m4a), four)
    host4a = sharding.unshard(s4a)  # what a checkpoint stores
    saved = _npz_roundtrip(host4a, os.path.join(tmp, "state.npz"))
    back = sharding.shard_runs(saved, four.mesh)  # restored onto 4 devices again
    roundtrip_exact, resharded_exact = _exact(saved, host4a), _exact(back, s4a)
    s4b, _ = four.chunk(s4a)
    r4b, _ = four.chunk(back)
    r1b, _ = one.chunk(saved)  # the 4-device save resumed on 1 device
    ekeys = jax.random.split(jax.random.PRNGKey(7), spec.num_runs)
    ev4, ev1 = four.evaluate(s4b.actor.params, ekeys), one.evaluate(s1b.actor.params, ekeys)
    try:
        sharding.resolve_devices(3, spec.num_runs)
        bad = ""
    except ValueError as e:
        bad = str(e)
    return {"devices": jax.device_count(), "collectives": collectives(hlo), **facts,
            "nonfinite": np.asarray(s4b.nonfinite).tolist(),
            "sharded_vs_one": _compare(s4b, s1b), "resumed_vs_one": _compare(r1b, s1b),
            "resumed_vs_sharded": _compare(r1b, s4b), "npz_roundtrip_exact": roundtrip_exact,
            "resharded_back_exact": resharded_exact and _exact(r4b, s4b),
            "eval_max_abs": float(np.max(np.abs(np.asarray(ev4) - np.asarray(ev1)))),
            "bad_devices_error": bad, "all_picks": {str(n): len(sharding.resolve_devices("all", n)) for n in (8, 6, 5)},
            "loop_exact": _loop_matches(four, spec, s4b, tmp), "precompile": _precompile_on_the_mesh(spec, tmp)}


def _precompile_on_the_mesh(spec, tmp: str) -> dict:
    """The scan loop on 4 devices with and without ``precompile``: XLA compiles of each (counted by
    jax.monitoring; the programs compiled ahead from ``jax.eval_shape`` must carry the run
    sharding, else the chunk would compile again) and whether the final states are equal."""
    import jax

    from foda_jax.runner import loop

    compiles = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: compiles.append(name) if name.endswith("backend_compile_duration") else None)
    counts, states = {}, {}
    for pre in (False, True):
        jax.clear_caches()
        start = len(compiles)
        out = loop.run(spec, os.path.join(tmp, f"pre-{pre}"), _options(devices=4, precompile=pre), log=lambda *a: None)
        counts[str(pre)], states[pre] = len(compiles) - start, out["state"]
    return {"compiles": counts, "same_state": _exact(states[False], states[True])}


def _loop_matches(four, spec, want, tmp: str) -> bool:
    """The scan loop with ``four`` as its programs (what --devices wires) ends in state ``want``."""
    from foda_jax.runner import loop

    orig = loop.Programs  # the loop's Programs gives ``four``, so its compiled programs are reused
    loop.Programs = lambda *a, **k: four
    try:
        out = loop.run(spec, os.path.join(tmp, "run"), _options(), log=lambda *a: None)
    finally:
        loop.Programs = orig
    with open(os.path.join(tmp, "run", "metrics.csv")) as f:
        rows = sum(1 for _ in f) - 1
    return _exact(out["state"], want) and rows == 2 * spec.num_runs


def _host(tmp: str) -> dict:
    """One process of a multi-host launch (or the single-process reference): this host's runs."""
    import jax

    if os.environ.get("JAX_COORDINATOR_ADDRESS"):  # the jax.distributed launch
        jax.distributed.initialize(coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
                                   num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
                                   process_id=int(os.environ["JAX_PROCESS_ID"]))
    from foda_jax.runner import sharding
    from foda_jax.runner.programs import Programs

    ag, spec = _setup()
    sl = sharding.host_slice(spec.num_runs)
    mine = sharding.host_spec(spec, sl)
    progs = Programs(ag, CHUNK, EVAL_EPISODES, sharding.run_mesh(sharding.resolve_devices(None, mine.num_runs)))
    st = progs.init(mine.keys, mine.hypers)
    hlo = progs.chunk.lower(st).compile().as_text()
    st, _ = progs.chunk(st)
    host = sharding.unshard(st.actor.params)
    sums = np.sum([np.abs(x).reshape(mine.num_runs, -1).sum(1) for x in jax.tree_util.tree_leaves(host)], 0)
    return {"start": sl.start, "stop": sl.stop, "local_devices": progs.num_devices,
            "global_devices": jax.device_count(), "collectives": collectives(hlo),
            "run_dir": sharding.host_run_dir(tmp, sl), "actor_sum": sums.tolist()}


def _host_loop(tmp: str) -> dict:
    """foda_jax.runner.host_loop on 4 devices and on 1 (same host envs, keys, runs); returns the facts."""
    import jax
    import jax.numpy as jnp

    from foda_jax.envs import make
    from foda_jax.runner import host_loop, sharding
    from foda_jax.runner.programs import Programs
    from test_host_loop import JaxHostEnv  # this file's folder is on sys.path in script mode

    ag, spec = _setup()
    penv = make("pendulum")
    envs = lambda r, lab, n, L: JaxHostEnv(penv, n, spec.keys[r])  # noqa: E731
    outs, rows = {}, []
    for d in (4, 1):
        out = host_loop.run(spec, os.path.join(tmp, f"d{d}"), _options(devices=d), log=lambda *a: None,
                            env_factory=envs, eval_env_factory=envs)
        outs[d] = out["state"]
        with open(os.path.join(tmp, f"d{d}", "metrics.csv")) as f:
            rows.append(sum(1 for _ in f) - 1)
    progs = Programs(ag, mesh=sharding.run_mesh(4))
    st = progs.host_init(spec.keys, spec.hypers)
    E, obs = spec.cfg.num_envs, jnp.zeros((spec.num_runs, spec.cfg.num_envs, penv.obs_dim))
    trans = JaxHostEnv(penv, E, spec.keys[0]).step(np.zeros((E, penv.act_dim), np.float32))[1]
    trans = host_loop.Transition(**{f: np.stack([np.asarray(trans[f], dt)] * spec.num_runs)
                                    for f, dt in host_loop._DTYPES.items()})
    running_t = np.zeros((spec.num_runs, E), np.int32)
    hlo = progs.step.lower(st, trans, running_t, obs).compile().as_text()
    devs = {s.device for x in jax.tree_util.tree_leaves(outs[4]) for s in x.addressable_shards}
    return {"collectives": collectives(hlo), "shard_devices": len(devs), "metrics_rows": rows,
            "four_vs_one": _compare(outs[4], outs[1])}


if __name__ == "__main__":
    t = time.time()
    mode, tmp_dir = sys.argv[1], sys.argv[2]
    res = {"child": _child, "hostloop": _host_loop}.get(mode, _host)(tmp_dir)
    print("RESULT " + json.dumps({**res, "wall_s": time.time() - t}), flush=True)
