"""The pieces both estimator families share (the norm-observation family in ``norm``, the
systematic family in ``systematic``). Each module is named for what it is and imports only
models, measurement, data and the shared modules listed above it:

- ``convergence``: the one stopping rule of every iterative fit (its step in sigma units, a
  tolerance, an iteration cap), its refusal and its ``Convergence`` record.
- ``lsq``: least-squares tools (central-difference Jacobians, Gauss-Newton for a few unknowns,
  first-order covariance propagation, explicit and implicit).
- ``triadfit``: ``TriadFit``, a fitted triad (model, covariance, residual statistics).
- ``noise``: the noise weights of a fit: the noise model from the sidecar or from the data
  (``noise_for``), and its densities for the document.
- ``fitcheck``: does a fit's chi-square agree with the noise model (``chi2_check``); the Birge
  ratio that scales its sigmas when it does not; the dof of a noise mixed from several
  estimates (``pooled_noise_dof``).
- ``partial``: a calibration with NaN where the data cannot give a value and the reason why.
- ``graphs``: the GTSAM glue of every factor graph (checked custom factors, priors,
  Levenberg-Marquardt to the stopping rule, marginal covariances).
- ``unify``: the frame unification solvers (C_d_b, theta4, lambda4, tilt; section 2).
- ``body``: the body-frame values of a calibration (M_g = T_g C_d_b and its sigmas) from a
  unification.
- ``plausibility``: the checks around a fit (dead channels before, implausible values after).
"""
