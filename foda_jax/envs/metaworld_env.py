"""MetaWorld v3 (metaworld 3.0.0) on the host's CPU MuJoCo (family "host").

MetaWorld steps ``mujoco`` in Python, so it cannot be jitted. :class:`HostVecEnv`
is a host-side vectorised env that does the SAME bookkeeping as
:mod:`foda_jax.envs.wrapper` (auto-reset with fresh randomness per episode,
true final ``next_obs``, t, C_t, s0, terminated vs truncated) and returns numpy
arrays with the fields of :class:`foda_jax.envs.wrapper.Transition`. Its envs
are one gymnasium ``SyncVectorEnv`` with same-step autoreset.

Every MT1 task of the installed metaworld is available
(:func:`foda_jax.envs.sim_names.metaworld_tasks`), as ours (``reach``) or
MetaWorld's name (``reach-v3``). Tasks follow MetaWorld's MT1 benchmark:
``metaworld.MT1(env_name, seed)`` pre-samples 50 goal / object
configurations ("tasks", goal visible in the 39-d observation); every
episode of every env draws one of them at random (``set_task`` before
``reset``), like MetaWorld's own ``Meta-World/MT1`` gymnasium env (its
RandomTaskSelectWrapper). MetaWorld never reports ``terminated`` (success
does not end an episode); its own limit ``max_path_length`` (500) is set to
our ``episode_length``, so MetaWorld reports ``truncated`` on that step.
``info['success']`` is MetaWorld's per-step success flag. Actions are in
[-1, 1]^4.
"""
from __future__ import annotations

import functools
from typing import Callable, Dict, Optional, Tuple

import numpy as np

from foda_jax.envs.base import EnvSpec
from foda_jax.envs.sim_names import METAWORLD_SUFFIX, metaworld_tasks

# The fields of foda_jax.envs.wrapper.Transition, in order.
TRANSITION_FIELDS = ("obs", "action", "reward", "next_obs", "terminated", "truncated",
                     "t", "ret", "s0")


def metaworld_name(name: str) -> str:
    """Our name (``"stick-push"``) or MetaWorld's (``"stick-push-v3"``) -> MetaWorld's.

    Any MT1 task of the installed metaworld (:func:`sim_names.metaworld_tasks`).
    """
    _metaworld()  # a missing package is an ImportError, not an unknown task
    ours = name[:-len(METAWORLD_SUFFIX)] if name.endswith(METAWORLD_SUFFIX) else name
    if ours not in metaworld_tasks():
        raise ValueError(f"unknown MetaWorld task {name!r}; valid: {', '.join(metaworld_tasks())}")
    return ours + METAWORLD_SUFFIX


def _metaworld():
    """The metaworld module, with a clear error if it is missing."""
    try:
        import metaworld
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("MetaWorld tasks need metaworld==3.0.0 "
                          f"(pip install -e '.[metaworld]'): {e}") from e
    return metaworld


def touching_object(env, object_geom_id: int) -> bool:
    """MetaWorld's ``SawyerXYZEnv.touching_object`` over MuJoCo's contact arrays.

    Whether both gripper pads push on geom ``object_geom_id`` (a positive summed
    contact force for each pad), the same value as MetaWorld's, whose Python
    loop over ``data.contact`` takes a quarter of a stick-push step
    (docs/performance.md). The forces are summed in the same contact order.
    """
    data = env.data
    g1, g2 = data.contact.geom1, data.contact.geom2
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)
    forces = []
    for pad in ("leftpad_geom", "rightpad_geom"):
        pad_id = data.geom(pad).id
        hits = data.contact.efc_address[on_object & ((g1 == pad_id) | (g2 == pad_id))]
        forces.append(sum(data.efc_force[a] for a in hits))
    return 0 < forces[0] and 0 < forces[1]


def _random_task_env(env_cls, tasks, rng: np.random.Generator, episode_length: int):
    """One MetaWorld env for a gymnasium vector env: every reset draws one of ``tasks`` and a
    fresh env seed from ``rng``; MetaWorld's own ``max_path_length`` is ``episode_length``."""
    import gymnasium

    class RandomTaskEpisodes(gymnasium.Wrapper):
        """Each reset: ``set_task`` (a random MT1 task), ``seed`` (fresh), then MetaWorld's reset."""

        def reset(self, *, seed=None, options=None):
            """Start an episode of a random task; ``seed`` / ``options`` are unused (own stream)."""
            raw = self.env.unwrapped
            raw.set_task(tasks[int(rng.integers(len(tasks)))])
            raw.seed(int(rng.integers(2**31 - 1)))
            return self.env.reset()

    env = env_cls()
    env.max_path_length = int(episode_length)
    env.touching_object = functools.partial(touching_object, env)  # this env only; same values
    return RandomTaskEpisodes(env)


def _step_success(info: Dict[str, object], done: np.ndarray) -> np.ndarray:
    """MetaWorld's success flag of every env's step, bool [num_envs]: a same-step autoreset
    moves an ended episode's step info to ``info["final_info"]``."""
    zeros = np.zeros(done.shape, np.float64)
    now = np.asarray(info.get("success", zeros), np.float64)
    final = np.asarray((info.get("final_info") or {}).get("success", zeros), np.float64)
    return np.where(done, final, now) > 0.5


class HostVecEnv:
    """``num_envs`` MetaWorld envs stepped on the host, with FoDA's bookkeeping.

    The envs are one gymnasium ``SyncVectorEnv`` with same-step autoreset
    (``info["final_obs"]`` is an ended episode's true last observation);
    this class adds t, C_t, s0 and the Transition fields.

    Attributes:
      obs_dim, act_dim, episode_length, num_envs: sizes (39, 4, 500 by default).
      obs: [num_envs, obs_dim] float32, the observations to act from.
      t: [num_envs] int32, index of the next transition in each episode.
      ret: [num_envs] float32, return of each episode so far.
      s0: [num_envs, obs_dim] float32, each episode's first observation.
      episodes: [num_envs] int32, finished episodes per env.
    """

    def __init__(self, name: str, num_envs: int, seed: int, episode_length: int = 500,
                 task_seed: Optional[int] = None, first: int = 0):
        """Build ``num_envs`` copies of task ``name`` (ours or MetaWorld's spelling) sharing one
        MT1 task set.

        ``task_seed`` (default ``seed``) seeds MT1's 50 goals; ``seed`` seeds the
        per-env episode streams (env i uses ``default_rng([seed, first + i])``). An
        evaluation env can share the training goals with the same ``task_seed``
        and a different ``seed``. ``first``: the index of this object's first env
        in a larger vector env, so that pieces ``(first=0, num_envs=a)`` and
        ``(first=a, num_envs=b)`` together step exactly like one of ``a + b`` envs.
        """
        from gymnasium.vector import AutoresetMode, SyncVectorEnv

        mw = _metaworld()
        mw_name = metaworld_name(name)
        bench = mw.MT1(mw_name, seed=int(seed if task_seed is None else task_seed))
        tasks, cls = list(bench.train_tasks), bench.train_classes[mw_name]
        rngs = [np.random.default_rng([int(seed), int(first) + i]) for i in range(num_envs)]
        self._vec = SyncVectorEnv([functools.partial(_random_task_env, cls, tasks, rng, episode_length)
                                   for rng in rngs], copy=False, autoreset_mode=AutoresetMode.SAME_STEP)
        self.name = mw_name[:-len(METAWORLD_SUFFIX)]
        self.num_envs, self.episode_length = int(num_envs), int(episode_length)
        self.obs_dim = int(np.prod(self._vec.single_observation_space.shape))
        self.act_dim = int(np.prod(self._vec.single_action_space.shape))
        self.obs = np.zeros((num_envs, self.obs_dim), np.float32)
        self.s0 = np.zeros_like(self.obs)
        self.t = np.zeros(num_envs, np.int32)
        self.ret = np.zeros(num_envs, np.float32)
        self.episodes = np.zeros(num_envs, np.int32)

    def reset(self) -> np.ndarray:
        """Reset every env (random MT1 task, fresh seed); obs [num_envs, obs_dim] float32 (t=0, C=0, s0=obs)."""
        obs, _ = self._vec.reset()
        self.obs = np.asarray(obs, np.float32).reshape(self.num_envs, self.obs_dim)
        self.s0, self.t[:], self.ret[:] = self.obs.copy(), 0, 0.0
        return self.obs.copy()

    def step(self, actions: np.ndarray) -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
        """Step every env with ``actions`` [num_envs, act_dim] (clipped to [-1, 1]).

        Returns ``(obs, trans)``: ``obs`` [num_envs, obs_dim] float32 to act from
        next (a fresh episode's first obs where one ended), and ``trans`` with the
        :data:`TRANSITION_FIELDS` as numpy arrays with the wrapper's dtypes (obs,
        action, next_obs, s0, reward, ret float32; t int32; terminated, truncated
        bool; ``next_obs`` is the true final obs at an episode end) plus
        ``trans["info"] = {"success": bool [num_envs]}``. ``terminated`` is
        MetaWorld's (never set); ``truncated`` is the time limit at
        ``episode_length``.
        """
        actions = np.clip(np.asarray(actions, np.float32).reshape(self.num_envs, self.act_dim),
                          -1.0, 1.0)
        obs, reward, terminated, truncated, info = self._vec.step(actions)
        obs = np.asarray(obs, np.float32).reshape(self.num_envs, self.obs_dim)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        done = terminated | truncated
        if not np.array_equal(truncated, ~terminated & (self.t + 1 >= self.episode_length)):
            raise RuntimeError(f"MetaWorld {self.name}: time limit out of step with t={self.t.tolist()}")
        next_obs = obs.copy()
        for i in np.flatnonzero(done):
            next_obs[i] = info["final_obs"][i]
        reward = np.asarray(reward, np.float32)
        ret = self.ret + reward
        trans = dict(obs=self.obs, action=actions, reward=reward, next_obs=next_obs,
                     terminated=terminated, truncated=truncated, t=self.t.copy(), ret=ret,
                     s0=self.s0.copy(), info={"success": _step_success(info, done)})
        self.s0[done] = obs[done]
        self.obs, self.t = obs, np.where(done, 0, self.t + 1).astype(np.int32)
        self.ret = np.where(done, 0.0, ret).astype(np.float32)
        self.episodes += done
        return self.obs.copy(), trans

    def close(self) -> None:
        """Release the MuJoCo resources of every env."""
        self._vec.close()


def _not_jittable(*_args, **_kwargs):
    raise RuntimeError("MetaWorld (family 'host') runs CPU MuJoCo on the host and cannot be "
                       "jitted or vmapped; use foda_jax.envs.metaworld_env.HostVecEnv("
                       "spec.name, num_envs, seed, spec.episode_length) instead of "
                       "spec.reset / spec.step / batch_reset / batch_step.")


def make(name: str, episode_length: int = 500) -> EnvSpec:
    """EnvSpec (family ``"host"``) carrying obs_dim / act_dim / episode_length.

    Its ``reset`` / ``step`` raise a RuntimeError (MetaWorld is not jittable);
    step the task with :class:`HostVecEnv` instead.
    """
    env = _metaworld().env_dict.ALL_V3_ENVIRONMENTS[metaworld_name(name)]()
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    env.close()
    ours = metaworld_name(name)[:-len(METAWORLD_SUFFIX)]
    return EnvSpec(name=ours, obs_dim=obs_dim, act_dim=act_dim, episode_length=int(episode_length),
                   reset=_not_jittable, step=_not_jittable, family="host")


# --- how the host loop builds a run's envs ---------------------------------
EVAL_SEED_OFFSET = 1_000_003  # eval envs use seed + this (disjoint from training envs)
EnvFactory = Callable[[int, Dict[str, object], int, int], object]  # (run, label, num_envs, episode_length)


def metaworld_recipe(task: str, label: Dict[str, object], num_envs: int, episode_length: int,
                     seed_offset: int = 0, first: int = 0) -> Tuple[Callable[..., "HostVecEnv"], tuple]:
    """Run ``label``'s env as a picklable (constructor, args) pair: ``num_envs`` envs of ``task``
    seeded by the label's seed plus ``seed_offset`` (what a worker process builds); ``first``:
    the piece's first env index within the run's env (see :class:`HostVecEnv`)."""
    return HostVecEnv, (task, int(num_envs), int(label["seed"]) + seed_offset, int(episode_length), None,
                        int(first))


def metaworld_factory(task: str, seed_offset: int = 0) -> EnvFactory:
    """Env factory: run r gets ``HostVecEnv(task, num_envs, seed_r + seed_offset, episode_length)``."""
    def factory(r, label, num_envs, episode_length):
        """Run r's host env: its label's seed plus the offset."""
        ctor, args = metaworld_recipe(task, label, num_envs, episode_length, seed_offset)
        return ctor(*args)
    return factory
