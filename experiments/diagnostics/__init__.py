"""One-question tools, each ``python -m experiments.diagnostics.NAME --help``; the page citing each
number it measured names the command.

* ``cpu_peer``: our SAC and FoDA against Brax's SAC on a CPU, one process (docs/performance.md);
* ``cpu_pieces``: that comparison's pieces, learner, chunk, env step and matmuls (docs/performance.md);
* ``determinism``: is the simulator bit-reproducible on this device (docs/runs.md)?
* ``host_halves``: the host loop's runs in two halves against all at once, side by side (docs/performance.md);
* ``kernel_count``: the kernels of one compiled learn step (docs/performance.md);
* ``lr_cost``: what foda-lr's buffer refresh costs (docs/methods.md);
* ``metaworld_contacts``: our MetaWorld contact test against MetaWorld's, side by side (docs/performance.md);
* ``profile_chunk``: where the device time of a chunk goes, from a ``jax.profiler`` trace;
* ``resume_check``: does a resumed run match an uninterrupted one on this device (docs/runs.md)?
* ``schedule_check``: XLA's command-buffer modes, serial against concurrent (docs/performance.md);
* ``stability``: a results folder's ``stability.md`` table over a window of env steps (docs/results.md).
"""
