"""Evaluate a trained run: mean and std of the return over fresh episodes.

``python -m foda_jax.evaluate RUN_DIR [--run NAME] [--eval-episodes N] [--seed S]
[--step K] [--html out.html] [--video out.mp4]``

Every run of the program is evaluated (one line each) unless ``--run``
chooses one. A multi-host run's directory (its ``hostI-of-H/`` folders)
reads as one program: its runs are every host's, indexed and named as one
process would have them. Episodes are played by the mean action tanh(mu)
(``--sample``: draws from the policy) on the run's own task, from ``--seed``
(independent of the training and evaluation keys of the run); each episode counts its
rewards up to its termination or time limit. MetaWorld also reports the
success rate. ``--html`` writes one episode of a Brax task as an interactive
page; ``--video`` renders one with mujoco (docs/policies.md).
Exit codes: 0 done, 2 bad input (run directory, run, checkpoint, task, flags; a checkpoint that
is not the run's own, e.g. another run's copied into ``checkpoints/``, is refused), 5 out of
memory (``--eval-episodes`` whose envs cannot fit, refused before they are allocated, or an
allocation that fails while they play).
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from typing import Dict, List, Optional

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import envs, flag_types, policy as policy_lib, render
from foda_jax.agent import env_kwargs
from foda_jax.config import ConfigError
from foda_jax.errors import one_line
from foda_jax.envs import wrapper
from foda_jax.runner import compile_cache, memory
from foda_jax.runner.report import names
from foda_jax.runner.rundir import failures, runinfo

EXIT_OK, EXIT_BAD_INPUT, EXIT_MEMORY = 0, 2, failures.EXIT_MEMORY
# an episode's bytes counted this many times: the scan's carry in and out, and the step's temporaries
EPISODE_COPIES = 4


def task_spec(cfg):
    """The EnvSpec of ``cfg``'s task (built once per task and Brax backend)."""
    return _spec(cfg.env, tuple(sorted(env_kwargs(cfg).items())))


@functools.lru_cache(maxsize=8)
def _spec(env: str, kwargs: tuple):
    return envs.make(env, **dict(kwargs))


def episode_returns(policy, spec, key, episodes: int) -> np.ndarray:
    """Returns [episodes] of ``policy`` on jittable task ``spec``: one episode per env, from ``key``.

    The same episodes and sums as the training driver's evaluation
    (:func:`foda_jax.train.make_eval`) for the same key: ``batch_reset(spec,
    key, episodes)``, then ``episode_length`` steps with rewards counted
    until each env's first termination or truncation.
    """
    return np.asarray(_returns_program(policy.apply, policy.deterministic, spec, episodes)(policy.params, key))


@functools.lru_cache(maxsize=16)
def _returns_program(apply, deterministic: bool, spec, episodes: int):
    """The jitted ``(params, key) -> returns [episodes]`` of :func:`episode_returns`."""
    def run(params, key):
        env = wrapper.batch_reset(spec, key, episodes)

        def body(carry, k):
            env, alive, total = carry
            a = apply(params, env.obs) if deterministic else apply(params, env.obs, k)
            env, tr = wrapper.batch_advance(spec, env, a)
            total = total + jnp.where(alive > 0, tr.reward, 0.0)
            alive = alive * (1.0 - (tr.terminated | tr.truncated).astype(jnp.float32))
            return (env, alive, total), None

        keys = jax.random.split(jax.random.fold_in(key, 1), spec.episode_length)
        init = (env, jnp.ones((episodes,)), jnp.zeros((episodes,)))
        (_, _, total), _ = jax.lax.scan(body, init, keys)
        return total
    return jax.jit(run)


def host_episode_returns(policy, spec, seed: int, episodes: int):
    """(returns [episodes], success [episodes] bool) on a MetaWorld task (host-stepped).

    The run's MT1 goals (task seed = the run's seed), episode streams from ``seed``.
    """
    from foda_jax.envs.metaworld_env import HostVecEnv

    env = HostVecEnv(spec.name, episodes, seed, spec.episode_length,
                     task_seed=int(policy.label.get("seed", 0)))
    key = jax.random.PRNGKey(seed)
    total, alive, success = np.zeros(episodes), np.ones(episodes, bool), np.zeros(episodes, bool)
    try:
        obs = env.reset()
        for _ in range(spec.episode_length):
            key, k = jax.random.split(key)
            a = np.asarray(policy(obs) if policy.deterministic else policy(obs, k))
            obs, tr = env.step(a)
            total += np.where(alive, tr["reward"], 0.0)
            success |= alive & tr["info"]["success"]
            alive &= ~(tr["terminated"] | tr["truncated"])
            if not alive.any():
                break
    finally:
        env.close()
    return total, success


def check_episode_memory(spec, episodes: int, act_dim: int) -> int:
    """The bytes ``episodes`` envs of jittable task ``spec`` need at once (their states,
    observations, actions and returns, :data:`EPISODE_COPIES` times); a one-line MachineError
    (exit 5) if the device (on the CPU: the least host limit) cannot hold them."""
    # shapes only: an abstract key of PRNGKey's type, no draw is run
    one = jax.eval_shape(lambda k: wrapper.batch_reset(spec, k, 1), jax.ShapeDtypeStruct((2,), jnp.uint32))
    per_env = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(one)) + 4 * (act_dim + 3)
    need = per_env * episodes * EPISODE_COPIES
    have, where = memory.available(jax.default_backend() == "cpu")
    if have is not None and need > have:
        hb = runinfo.human_bytes
        raise failures.MachineError(f"--eval-episodes {episodes}: the episodes' envs need about {hb(need)} "
                                    f"({episodes} x {per_env} B x {EPISODE_COPIES}) but {where} has {hb(have)}; "
                                    f"use fewer --eval-episodes", EXIT_MEMORY)
    return need


def evaluate(policy, episodes: int = 10, seed: int = 0, spec=None) -> Dict[str, object]:
    """Mean/std return (and MetaWorld's success rate) of ``policy`` over ``episodes`` from ``seed``.

    ``spec``: the task's EnvSpec (default: built from ``policy.cfg``; pass one
    to share its compiled episodes between runs). Returns a JSON-ready dict:
    run name, label, env step, source, episodes, seed, ``returns``
    [episodes], ``mean``, ``std`` (and ``success_rate``).
    """
    if episodes <= 0:
        raise ConfigError(f"--eval-episodes must be positive, got {episodes}")
    spec = spec if spec is not None else task_spec(policy.cfg)
    if spec.family != "host":
        check_episode_memory(spec, episodes, policy.act_dim)
    out: Dict[str, object] = {"run": policy.name, "label": policy.label, "env_step": policy.env_step,
                              "source": policy.source, "episodes": episodes, "seed": seed}
    if spec.family == "host":
        returns, success = host_episode_returns(policy, spec, seed, episodes)
        out["success_rate"] = float(np.mean(success))
    else:
        returns = episode_returns(policy, spec, jax.random.PRNGKey(seed), episodes)
    out.update(returns=[float(x) for x in returns], mean=float(np.mean(returns)), std=float(np.std(returns)))
    return out


def parser() -> argparse.ArgumentParser:
    """The evaluation CLI's argument parser."""
    p = flag_types.OneLineParser(prog=flag_types.prog_name("python -m foda_jax.evaluate"), description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    a = p.add_argument
    a("run_dir", metavar="RUN_DIR", help="a training run's output directory (a multi-host run's: the folder "
                                         "holding its hostI-of-H/ folders)")
    a("--run", default=None, help="index or name of one run (e.g. 0, foda_seed1, foda_eta0-5_seed1); "
                                  "default: every run")
    a("--eval-episodes", dest="episodes", metavar="N", type=flag_types.integer, default=10,
      help="evaluation episodes per run (default 10)")
    flag_types.add_alias(p, "--episodes", "episodes", flag_types.integer)
    a("--seed", type=flag_types.integer, default=0, help="seed of the evaluation episodes (default 0)")
    a("--step", default=None, metavar="K",
      help="env step of the checkpoint or policy export to load, or 'best' (the export with the best "
           "eval return); default: the newest")
    a("--source", choices=policy_lib.SOURCES, default="auto",
      help="read the actor from a checkpoint, a policy export, or whichever has --step (default auto)")
    a("--sample", action="store_true", help="sample actions from the policy instead of its mean action")
    a("--html", default=None, metavar="OUT.html", help="write one episode as an interactive page (Brax tasks)")
    a("--video", default=None, metavar="OUT.mp4",
      help="render one episode with mujoco (Brax and Playground tasks; needs MUJOCO_GL; .mp4 or .gif)")
    a("--json", default=None, metavar="OUT.json", help="also write the results as JSON")
    a("--compile-cache", default=None, metavar="DIR",
      help="XLA compilation cache ('off' to disable; default $JAX_COMPILATION_CACHE_DIR or ~/.cache/foda_jax/xla)")
    return p


def _step(text: Optional[str]):
    if text is None or text == "best":
        return text
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"--step must be an env step or 'best', got {text!r}") from None


def _runs(args) -> List[object]:
    """The runs to evaluate: the one of --run, else every run of the program."""
    if args.run is not None:
        return [args.run]
    labels = policy_lib.run_labels(args.run_dir, args.step, args.source)
    if (args.html or args.video) and len(labels) > 1:
        raise ConfigError(f"--html / --video draw one run; choose it with --run "
                          f"({', '.join(names.run_names(labels))})")
    return list(range(len(labels)))


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``python -m foda_jax.evaluate`` / ``foda-evaluate``."""
    args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return _main(args)
    except failures.MachineError as e:
        return _fail(e, e.exit_code)
    except (ConfigError, ValueError, FileNotFoundError, ImportError) as e:
        machine = failures.classify(e, "evaluating")  # XLA's out of memory is a ValueError too
        return _fail(machine, machine.exit_code) if machine else _fail(e, EXIT_BAD_INPUT)
    except Exception as e:
        machine = failures.classify(e, "evaluating")
        if machine is None:
            raise
        return _fail(machine, machine.exit_code)


def _fail(e: BaseException, code: int) -> int:
    """Print ``error: <first line of e>`` on stderr; return ``code``."""
    print(f"error: {one_line(e)}", file=sys.stderr)
    return code


def _main(args) -> int:
    compile_cache.enable(args.compile_cache)
    step = _step(args.step)
    args.step = step
    if args.episodes <= 0:
        raise ConfigError(f"--eval-episodes must be positive, got {args.episodes}")
    results = []
    for run in _runs(args):
        pi = policy_lib.load_policy(args.run_dir, run=run, step=step, deterministic=not args.sample,
                                    source=args.source)
        if args.html:  # before any episode is played: fail fast
            render.check_html(pi.cfg)
        if args.video:
            render.check_video(pi.cfg, args.video)
        res = evaluate(pi, args.episodes, args.seed, task_spec(pi.cfg))
        results.append(res)
        extra = f", success {res['success_rate']:.2f}" if "success_rate" in res else ""
        print(f"{res['run']:<24s} env step {res['env_step']:>9d}  return {res['mean']:10.2f} "
              f"+- {res['std']:.2f} over {args.episodes} episodes (seed {args.seed}){extra}")
        _draw(args, pi)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return EXIT_OK


def _draw(args, pi) -> None:
    """Write --html / --video of one episode of ``pi`` (seeded by --seed)."""
    if not (args.html or args.video):
        return
    spec = task_spec(pi.cfg)
    key = jax.random.PRNGKey(args.seed)
    if args.html:
        n = render.write_html(pi, spec, args.html, key)
        print(f"wrote {args.html} ({n} steps)")
    if args.video:
        n = render.write_video(pi, spec, args.video, key)
        print(f"wrote {args.video} ({n} frames)")


if __name__ == "__main__":
    raise SystemExit(main())
