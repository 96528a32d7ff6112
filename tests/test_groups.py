"""Run groups (foda_jax.runner.groups): the comparison's runs split by learner set compute what the
union program computes, run for run; learners a group does not train stay as they were."""
import jax
import numpy as np
import pytest

from conftest import tiny
from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import hyper_for
from foda_jax.runner import groups as rg
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import stack_hypers

METHODS = ("sac", "lfiw", "remert", "foda")


def test_run_groups_split_consecutive_runs_by_networks():
    """sac | lfiw, remert (one discriminator; ReMERT's bookkeeping rides along) | foda; one group: None."""
    runs = [m for m in METHODS for _ in range(2)]
    assert rg.run_groups(runs) == ((frozenset(), 2), (frozenset({"disc", "remert"}), 4),
                                   (frozenset({"disc", "value"}), 2))
    assert rg.run_groups(["foda"] * 3) is None
    assert rg.run_groups(["lfiw", "remert"]) is None
    assert rg.run_groups(["sac", "foda", "sac"]) == ((frozenset(), 1), (frozenset({"disc", "value"}), 1),
                                                     (frozenset(), 1))


def _union_and_grouped():
    """(initial state, state, metrics) of the union program and of the grouped one: one chunk of 120
    iterations each, warm-up (20) and learning in the same chunk ("any" phase, both branches compiled
    once, not a warm-up and a learning program per side). One hidden layer: what is grouped does not
    depend on the depth, and every program compiles faster."""
    cfg = tiny(env="pointmass", method="foda", learners=frozenset({"disc", "value", "remert"}), hidden=(16,),
               warmup_steps=40, num_envs=2)  # pointmass: 100-step episodes
    agent = build(cfg)
    groups = rg.run_groups(METHODS)
    keys = jax.random.split(jax.random.PRNGKey(3), len(METHODS))
    hypers = stack_hypers([hyper_for(m) for m in METHODS])
    out = []
    for g in (None, groups):
        progs = Programs(agent, 20, 1, groups=g)
        state = progs.init(keys, hypers)  # the same program both times: the persistent cache compiles it once
        state0 = jax.device_get(state)
        state, m = progs.chunk_of(120, "any")(state)  # episodes end: ReMERT's bookkeeping runs
        assert train.chunk_phase(cfg, 0, 120) == "any"  # the chunk holds both phases
        learning = jax.tree_util.tree_map(lambda x: x[:, train.first_learning_iter(cfg):], m)  # [R, 100]
        out.append((state0, jax.device_get(state), jax.device_get(learning)))
    return out


@pytest.fixture(scope="module")
def union_and_grouped():
    return _union_and_grouped()


def test_grouped_chunk_trains_each_run_as_the_union_program_does(union_and_grouped):
    """Actor, critics, temperature, envs and buffer of every run, and the discriminator and value net
    of the runs that use them, equal the union program's (to float rounding)."""
    (_, union, mu), (init, grouped, mg) = union_and_grouped
    close = lambda a, b: jax.tree_util.tree_map(  # noqa: E731
        lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-4, atol=2e-5), a, b)
    take = lambda t, i: jax.tree_util.tree_map(lambda x: x[i], t)  # noqa: E731
    for f in ("actor", "critic", "log_alpha", "env", "key", "step", "nonfinite"):
        close(getattr(union, f), getattr(grouped, f))
    close(union.replay.replace(ep_len=None), grouped.replay.replace(ep_len=None))
    # episode lengths (ReMERT's h) are recorded for the runs whose group has ReMERT: lfiw's and remert's
    ended = union.replay.ep_len >= 0
    assert ended[0].any() and ended[3].any()
    np.testing.assert_array_equal(union.replay.ep_len[1:3], grouped.replay.ep_len[1:3])
    assert (grouped.replay.ep_len[[0, 3]] == -1).all()
    close(take(union.disc, slice(1, 4)), take(grouped.disc, slice(1, 4)))  # lfiw, remert, foda
    close(take(union.value, 3), take(grouped.value, 3))  # foda
    # a learner a run does not use is not trained: sac's discriminator, the value net of all but foda
    close(take(init.disc, 0), take(grouped.disc, 0))
    close(take(init.value, slice(0, 3)), take(grouped.value, slice(0, 3)))
    assert not np.allclose(jax.tree_util.tree_leaves(take(init.disc.params, 1))[0],
                           jax.tree_util.tree_leaves(take(grouped.disc.params, 1))[0])  # lfiw's is trained
    assert set(mu) == set(mg)
    for k in mu:
        assert mg[k].shape == mu[k].shape, k
    np.testing.assert_allclose(mu["critic_loss"], mg["critic_loss"], rtol=2e-4, atol=2e-5)
    assert np.all(np.isnan(mg["disc_loss"][0])) and np.all(np.isfinite(mg["disc_loss"][1:]))
    assert np.all(np.isnan(mg["v_loss"][:3])) and np.all(np.isfinite(mg["v_loss"][3]))


def test_groups_need_one_device():
    """A mesh over several devices with groups is refused (the groups would straddle devices)."""
    class Mesh2:
        class devices:
            size = 2
    with pytest.raises(ValueError, match="one device"):
        Programs(build(tiny()), groups=((frozenset(), 1), (frozenset({"disc"}), 1)), mesh=Mesh2())
