"""Pictures of a trained policy: an interactive Brax page, or a MuJoCo video.

* :func:`write_html`: one episode of a Brax task as ``brax.io.html``'s
  interactive viewer page (the system and every step's body poses as JSON
  inside the page; the viewer's script loads from a CDN when opened). Needs
  no OpenGL.
* :func:`write_video`: one episode of a Brax or Playground task rendered
  frame by frame with ``mujoco.Renderer``, which needs an OpenGL context:
  ``MUJOCO_GL=egl`` (GPU) or ``osmesa`` (CPU, software), or a display for
  glfw. ``.mp4`` is written by mediapy (needs ffmpeg), ``.gif`` by imageio.

Both refuse other task families and missing prerequisites with a one-line
:class:`RenderError` (a ConfigError: the CLI exits 2).
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
from typing import List

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax.config import ConfigError
from foda_jax.envs import sim_names, wrapper

VIDEO_SUFFIXES = (".mp4", ".gif")
# The program check_gl runs in a fresh interpreter: exit 0 iff mujoco renders one frame.
GL_PROBE = """
import os
try:
    import mujoco
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
    r = mujoco.Renderer(m, 16, 16)
    r.update_scene(mujoco.MjData(m))
    r.render()
    r.close()
except Exception as e:
    print(f"{type(e).__name__}: {str(e).strip().splitlines()[0] if str(e).strip() else ''}", flush=True)
    os._exit(1)
"""


class RenderError(ConfigError):
    """A task or machine that cannot be drawn as asked; one line, CLI exit 2."""


def rollout(policy, spec, key) -> list:
    """One episode of ``policy`` on ``spec`` from ``key``: the env's inner states, reset state first.

    Up to and including the state after the step that ended the episode
    (termination or the time limit). ``policy``: a
    :class:`foda_jax.policy.Policy` (a sampling one draws its noise from ``key``).
    """
    first, states, alive = jax.device_get(_rollout_program(policy.apply, policy.deterministic, spec)(
        policy.params, key))
    n = int(np.sum(alive))  # steps taken while the episode was running
    return [first] + [jax.tree_util.tree_map(lambda x, i=i: x[i], states) for i in range(n)]


@functools.lru_cache(maxsize=8)
def _rollout_program(apply, deterministic: bool, spec):
    """The jitted ``(params, key) -> (first inner state, inner states [T], alive [T])`` of :func:`rollout`."""
    def run(params, key):
        k_env, k_act = jax.random.split(key)
        env = wrapper.reset(spec, k_env)

        def body(carry, k):
            env, alive = carry
            obs = env.obs[None]
            a = apply(params, obs) if deterministic else apply(params, obs, k)
            env, tr = wrapper.advance(spec, env, a[0])
            return (env, alive & ~(tr.terminated | tr.truncated)), (env.inner, alive)

        keys = jax.random.split(k_act, spec.episode_length)
        _, (states, alive) = jax.lax.scan(body, (env, jnp.asarray(True)), keys)
        return env.inner, states, alive
    return jax.jit(run)


def _brax_env(cfg):
    """Brax's raw env of ``cfg`` (for its System)."""
    from brax import envs as brax_envs

    from foda_jax.envs.brax_env import patch_clip_kwargs

    env = brax_envs.get_environment(cfg.env, backend=cfg.brax_backend)
    patch_clip_kwargs()
    return env


def write_html(policy, spec, path: str, key) -> int:
    """Write one episode of ``policy`` on Brax task ``spec`` as brax.io.html's viewer page; returns its steps."""
    cfg = policy.cfg
    check_html(cfg)
    from brax.io import html

    states = [inner.pipeline_state for inner in rollout(policy, spec, key)]
    page = html.render(_brax_env(cfg).sys, states)
    _write_text(path, page)
    return len(states) - 1


def _write_text(path: str, text: str) -> None:
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise RenderError(f"cannot write {path}: directory {parent} does not exist")
    with open(path, "w") as f:
        f.write(text)


def check_gl() -> None:
    """Raise RenderError (naming MUJOCO_GL) unless mujoco's renderer gets an OpenGL context here.

    Probed in a subprocess: a failing GL backend prints warnings, and some crash the process.
    """
    gl = os.environ.get("MUJOCO_GL")
    try:
        out = subprocess.run([sys.executable, "-c", GL_PROBE], capture_output=True, text=True, timeout=120)
        ok = out.returncode == 0
        why = (out.stdout.strip().splitlines() or out.stderr.strip().splitlines() or ["no output"])[-1]
    except subprocess.TimeoutExpired:
        ok, why = False, "the probe hung"
    if not ok:
        setting = f"MUJOCO_GL={gl}" if gl else "MUJOCO_GL is unset"
        raise RenderError(f"--video needs an OpenGL context for mujoco's renderer and none was made "
                          f"({setting}; set MUJOCO_GL=egl on a GPU machine or MUJOCO_GL=osmesa with "
                          f"OSMesa installed; last error: {why[:160]})")


def check_video(cfg, path: str) -> None:
    """Raise RenderError unless ``--video path`` can be made for ``cfg``'s task on this machine.

    In this order: the task family, an OpenGL context (naming MUJOCO_GL), the file format's writer.
    """
    if not cfg_family_ok(cfg):
        raise RenderError(f"--video renders Brax and Playground tasks with mujoco; {cfg.env} is neither")
    check_gl()
    _check_writer(path)


def check_html(cfg) -> None:
    """Raise RenderError unless ``cfg``'s task is a Brax task (what brax.io.html draws)."""
    if cfg.env not in sim_names.BRAX:
        raise RenderError(f"--html draws Brax tasks (brax.io.html); {cfg.env} is not one "
                          f"(--video renders Playground tasks)")


def _check_writer(path: str) -> None:
    """Raise RenderError unless ``path``'s format can be written here."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in VIDEO_SUFFIXES:
        raise RenderError(f"--video writes {' or '.join(VIDEO_SUFFIXES)}, got {path!r}")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise RenderError(f"cannot write {path}: directory {parent} does not exist")
    if suffix == ".mp4":
        import shutil

        if shutil.which("ffmpeg") is None:
            raise RenderError("--video out.mp4 needs ffmpeg on PATH (mediapy writes mp4 through it); "
                              "install ffmpeg or write a .gif")


def _model_and_capture(cfg):
    """(mujoco MjModel, qpos(inner state) -> [nq]) of a Brax or Playground task."""
    if cfg.env in sim_names.BRAX:
        return _brax_env(cfg).sys.mj_model, lambda inner: inner.pipeline_state.q
    if cfg.env in sim_names.DMC_TO_PLAYGROUND:
        from mujoco_playground import registry

        env = registry.load(sim_names.DMC_TO_PLAYGROUND[cfg.env], config_overrides={"impl": "jax"})
        return env.mj_model, lambda inner: inner.data.qpos
    raise RenderError(f"--video renders Brax and Playground tasks with mujoco; {cfg.env} is neither")


def write_video(policy, spec, path: str, key, size: int = 240, fps: int = 30) -> int:
    """Render one episode of ``policy`` to ``path`` (.mp4 or .gif, ``size`` x ``size``); returns its frames."""
    check_video(policy.cfg, path)
    import mujoco

    model, capture = _model_and_capture(policy.cfg)
    qpos = [capture(inner) for inner in rollout(policy, spec, key)]
    frames = _render_frames(mujoco, model, qpos, size)
    if path.lower().endswith(".gif"):
        import imageio

        imageio.mimsave(path, frames, duration=1.0 / fps)
    else:
        import mediapy

        mediapy.write_video(path, frames, fps=fps)
    return len(frames)


def cfg_family_ok(cfg) -> bool:
    """Whether ``cfg``'s task can be rendered by :func:`write_video` (Brax or Playground)."""
    return cfg.env in sim_names.BRAX or cfg.env in sim_names.DMC_TO_PLAYGROUND


def _render_frames(mujoco, model, qpos: List[np.ndarray], size: int) -> List[np.ndarray]:
    """uint8 frames [size, size, 3] of the model posed at each ``qpos``."""
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, size, size)
    frames = []
    try:
        for q in qpos:
            data.qpos[:] = np.asarray(q)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames
