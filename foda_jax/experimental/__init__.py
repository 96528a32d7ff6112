"""Experimental methods: this project's own, not the paper's.

* foda-lr (docs/methods.md, "foda-lr"): FoDA's weight with the critic loss
  also weighted by ``max(0, 1 + L)``, L the prefix log-ratio of each stored
  action between an actor snapshot and the current actor.
  :mod:`~foda_jax.experimental.logratio` computes L over the whole buffer
  (the refresh); :mod:`~foda_jax.experimental.foda_lr` holds the actor
  snapshot and the iterations on which the refresh is due.

On the Maze its weight passes; on long-episode tasks it breaks critic
training (docs/methods.md), so it is kept apart from the paper's methods.
The paper's path (sac, lfiw, foda and their variants) does not import this
package except through the method dispatch: :mod:`foda_jax.train.chunk`
calls :func:`~foda_jax.experimental.foda_lr.maybe_refresh`, which does
nothing unless foda-lr is compiled into the program (its ``logratio``
learner, ``Config.active_learners``). Nothing here imports
:mod:`foda_jax.train`, so either side may be imported first.
"""
