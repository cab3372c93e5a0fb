"""Systematic calibration: the navigation-error family of estimators.

The IMU turns through a rotation sequence and rests between turns; the strapdown solution
through every motion (attitude and velocity from the calibrated increments) must return to
zero velocity at each rest, and each rest must see gravity and the Earth rate. Every
calibration error builds up attitude and velocity errors through the rotations, so the same
states as the norm-observation family (T_a, b_a, M_g, b_g in the body frame b; optionally the
accelerometers' quadratic scale factor, inner lever arms and a gyro-accelerometer time offset)
follow without trusting any table angle. The model is ``sysid.model.strapdown``; three ways
of solving it:

- ``systematic-batch``: one joint Gauss-Newton fit of every rest and motion residual
  (``batch``);
- ``systematic-ekf``: a navigation-error-state Kalman filter through the stream, zero-velocity
  updates at rest through filterpy (``ekf``);
- ``systematic-graph`` / ``systematic-graph-incremental``: a GTSAM factor graph, one factor per
  rest and per motion, Levenberg-Marquardt or iSAM2 (``graph``).
"""
