"""Command line: flags -> Config + RunSpec -> the training loop. Bad input exits 2.

``python -m foda_jax.train --env=pendulum --method=foda --num-seeds=2``.
Comma lists in ``--method``, ``--eta0`` and ``--lfiw-temp`` build a grid of
runs (x seeds) that all share ONE compiled program (a vmap over Hyper).
``--resume RUN_DIR`` continues a run from its newest checkpoint
(docs/runs.md). One process writes a run directory at a time (its
``writer.lock``). SIGTERM and SIGINT stop the run at the end of its chunk
with a checkpoint; a second signal exits at once.

Exit codes (docs/runs.md): 0 done, 2 bad input (flags, run directory,
checkpoint; nothing was written), 3 stopped on a non-finite loss (every run
diverged, or one with ``--stop-on-diverge``), 4 could
not write (disk full, file-size limit), 5 out of memory, 130 stopped by
SIGINT, 143 stopped by SIGTERM.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

from foda_jax import flag_types, flags, launch
from foda_jax.config import ConfigError
from foda_jax.errors import one_line
from foda_jax.launch import config_from_args, resumed_layout, resumed_options  # noqa: F401 (their home before)
from foda_jax.runner import compile_cache, preempt
from foda_jax.runner.rundir import failures, lock
from foda_jax.runner.report.logs import NonFiniteError

EXIT_OK, EXIT_BAD_INPUT, EXIT_NONFINITE, EXIT_INTERRUPTED = 0, 2, 3, 130
EXIT_WRITE, EXIT_MEMORY = failures.EXIT_WRITE, failures.EXIT_MEMORY  # 4, 5; 143: SIGTERM


def parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (``--help`` documents every flag)."""
    p = flag_types.OneLineParser(prog=flag_types.prog_name("python -m foda_jax.train"), description=__doc__,
                                 formatter_class=flags.HelpFormatter)
    g = flags.argument_sections(p)
    g["task and method"].add_argument("--env", default="pendulum", type=flags.task_name,
                                      help="task name: " + flags.TASK_NAME_HELP)
    flags.add_run_flags(p, method_default="foda", steps_default="20000 on builtin tasks, 1M otherwise",
                        run_dir_default="runs/<env>-<method>-<time>")
    g["checkpoints"].add_argument("--resume", default=None, metavar="RUN_DIR",
                                  help="continue the run saved in RUN_DIR (docs/runs.md)")
    g["checkpoints"].add_argument("--resume-step", type=flag_types.integer, default=None, metavar="ENV_STEP",
                   help="with --resume: continue from this checkpoint instead of the newest "
                        "(newer ones are moved to RUN_DIR/discarded/)")
    g["checkpoints"].add_argument("--save-on-stop-after", type=flag_types.nonnegative, default=flags.SAVE_ON_STOP_AFTER_S,
                   metavar="SECONDS", help="on SIGTERM or SIGINT the run stops after its current chunk and "
                   "saves a checkpoint, unless the newest one is younger than this (docs/runs.md)")
    return p


def given_flags(argv: List[str]) -> dict:
    """The flags written on the command line ``argv`` (dest -> parsed value), defaults left out."""
    p = parser()
    for action in p._actions:  # argparse has no public way to drop every default
        action.default = argparse.SUPPRESS
    return vars(p.parse_args(argv))


def main(argv: Optional[List[str]] = None, callback=None) -> int:
    """Parse flags, run (or resume), print; one-line errors with the exit codes of the module doc.
    ``callback(env_steps, {run name: {metric: value}})``, if given, gets the metrics the logs
    write (:class:`foda_jax.runner.report.tracking.CallbackSink`; ``foda_jax.fit`` uses it)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(argv)
    args.callback = callback
    try:
        flags.check_args(args)
        compile_cache.enable(args.compile_cache)
        if args.resume is not None:
            return launch.resume(args, argv, given_flags(argv), parser().parse_args)
        if args.resume_step is not None:
            raise ConfigError("--resume-step needs --resume RUN_DIR")
        return launch.fresh(args, argv)
    except NonFiniteError as e:
        return _fail(e, EXIT_NONFINITE)
    except preempt.Stopped as e:
        return _fail(e, e.exit_code)
    except (ConfigError, lock.LockError) as e:
        return _fail(e, EXIT_BAD_INPUT)
    except failures.MachineError as e:
        return _fail(e, e.exit_code)
    except KeyboardInterrupt:  # before the run directory is locked (then SIGINT stops the run)
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        run_dir = args.resume or args.run_dir
        machine = failures.classify(e, "training", run_dir and os.path.join(run_dir, "checkpoints"))
        if machine is not None:
            return _fail(machine, machine.exit_code)
        if isinstance(e, (ValueError, FileNotFoundError, ImportError)):
            return _fail(e, EXIT_BAD_INPUT)
        raise


def _fail(e: BaseException, code: int) -> int:
    """Print ``error: <first line of e>`` on stderr; return ``code``."""
    print(f"error: {one_line(e)}", file=sys.stderr)
    return code
