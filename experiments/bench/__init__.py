"""Throughput benchmark of the learner, the simulators and training end to end.

``python -m experiments.bench [--quick] [--out DIR] [--sections S ...]``

Sections (see docs/performance.md):

* ``updates``: updates/s of the jitted learning step alone (a ``lax.scan`` of
  :func:`foda_jax.train.learn` over a pre-filled buffer) per method and
  network width, on a synthetic EnvSpec with cheetah-run's dims (17/6);
* ``seeds``: the same step vmapped over 1..128 seeds (aggregate, per seed);
* ``sim``: the wrapped ``batch_step`` alone, zero actions, in a scan (at
  the most envs also with uniform random actions, and the adapter alone);
* ``e2e``: env-steps/s of the scan loop's jitted, vmapped chunk
  (``make_chunk``: act + step + insert + learn) at two update ratios;
* ``peer``: Brax's own SAC trainer on the same env and sizes;
* ``host``: MetaWorld's host-stepped vector env alone (``HostVecEnv``,
  random actions), the ceiling of :mod:`foda_jax.host_loop`'s collection.

Every timed function is called twice untimed (compile + one warm run), then
``--repeats`` times under ``jax.block_until_ready``; rows report the median
(and min/max), the first call's wall time (compile included) and the jit
cache size (1 = no retracing). ``DIR/bench.json`` is rewritten after every
row (with a provisional ``DIR/bench.md``), and the finished run writes the
final ``DIR/bench.md``. Each section has a time
budget; a row is skipped (and marked so) once its section or the whole run
would overrun.

``--max-seconds`` (default 510 in full mode) limits the whole run, so a full
run fits a 10-minute job; ``--budget SECTION=SECONDS`` sets a section's.

The package, one module a part: :mod:`.sizes` (sections, budgets, sizes),
:mod:`.timing`, :mod:`.learner` (updates, seeds), :mod:`.groups`,
:mod:`.sim` (sim, host), :mod:`.e2e`, :mod:`.peer`, :mod:`.report` (budget,
table, JSON), :mod:`.sections` (each section's rows), :mod:`.cli`. This
module re-exports their names, so ``from experiments import bench`` reaches
them all (``experiments.diagnostics`` and the tests use it so).
"""
from experiments.bench.sizes import (BENCH_METHODS, BUDGETS, FIRST_ROW_ESTIMATE, FULL, QUICK,  # noqa: F401
                                     QUICK_BUDGETS, SECTIONS, SYNTH_ACT, SYNTH_EPISODE, SYNTH_OBS, TINY, Sizes,
                                     dims)
from experiments.bench.timing import cache_size, eager, measure, rate_row, stack_runs  # noqa: F401
from experiments.bench.learner import (LEARNER_VARIANTS, SEED_VARIANTS, bench_learner, fill_replay,  # noqa: F401
                                       learner_config, learner_name, learner_programs, one_update_program,
                                       prefilled_state, program_flops, synthetic_spec, variant_fields,
                                       variant_layout)
from experiments.bench.groups import (COMPARISON, bench_groups, comparison_groups, group_programs,  # noqa: F401
                                      groups_name)
from experiments.bench.sim import SIM_VARIANTS, SpecCache, bench_host, bench_sim, sim_body, sim_name  # noqa: F401
from experiments.bench.e2e import bench_e2e, e2e_config, e2e_name, e2e_plan, vmapped_chunk  # noqa: F401
from experiments.bench.peer import bench_peer, install_device_put_replicated_shim, peer_settings  # noqa: F401
from experiments.bench.report import Budget, Report  # noqa: F401
from experiments.bench.sections import Ctx, compare_peer, learner_items, run_rows, section_items  # noqa: F401
from experiments.bench.cli import (environment_info, main, parse_budgets, parse_sections, parser,  # noqa: F401
                                   run_limit, sizes_for, summary_text)
