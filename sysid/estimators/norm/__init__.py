"""The norm-observation family (Dong et al. 2018): every estimator eats the per-segment mean
outputs through the norm observation (eqs 3, 4; ``model.observation``), which is linear in the
triad parameters, then unifies the frames (``shared.unify``).

- ``triad``: one triad from the norm observation (eqs 7-11; the exact solution and its
  maximum-likelihood refinement) and the traditional multi-position fit.
- ``batch``: ``norm-exact``, ``norm-linear`` and ``traditional`` (``calibrate_segments``,
  ``BatchEstimator``).
- ``ekf``: the recursive form (``EkfEstimator``; the paper's K form, filterpy updates).
- ``graph``: the GTSAM factor graph, batch and iSAM2.
"""
