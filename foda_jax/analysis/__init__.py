"""Statistics and figures of a results directory, read from its per-run CSVs.

* :mod:`foda_jax.analysis.rundirs`: the runs of any directory as rows (a
  suite's results or task folder, a train run directory, a multi-host run's).
* :mod:`foda_jax.analysis.stats`: IQM, mean, performance profiles, probability
  of improvement, stratified bootstrap.
* :mod:`foda_jax.analysis.references`: fixed per-task (random, reference)
  scores for normalisation, and ``--refs`` files.
* :mod:`foda_jax.analysis.aggregate`: the per-variant aggregates.
* :mod:`foda_jax.analysis.tables`, :mod:`foda_jax.analysis.figures`: Markdown
  tables and matplotlib figures.
* :mod:`foda_jax.analysis.plot`: ``python -m foda_jax.analysis.plot RESULTS_DIR``
  (``foda-plot``) redraws everything.
"""
