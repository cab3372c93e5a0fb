"""sysid: norm-observation calibration of strapdown IMUs on a three-axis turntable
(Dong, Ren, Chen, Wang, Infrared and Laser Engineering 2018, 47(9):0917007), solved in batch,
by an EKF and by a factor graph, from streaming turntable data.

Conventions (every module follows them; docs/method.md restates the method)
-------------------------------------------------------------------------------------------------
Frames
    n  East-North-Up; gravity along -z_n; Earth rate ``w_e [0, cos L, sin L]``.
    k  the SIMU fixture frame on the inner gimbal; with every gimbal at true zero,
       x_k along the middle axis, y_k along the inner axis, z_k along the outer axis (up).
    b  the accelerometer parameter frame = the body frame: x_b along the x accelerometer,
       y_b in the plane of the x and y accelerometers.
    d  the gyro parameter frame, defined the same way from the gyro axes.
Rotations
    Active, right-handed; ``Rx(a) = [[1,0,0],[0,c,-s],[0,s,c]]``. ``C_a_b`` maps coordinates
    in b to coordinates in a: ``v_a = C_a_b @ v_b``. Turntable chain (outer gamma, middle
    alpha, inner beta): ``C_n_k = Rx(tilt_x0) Ry(tilt_y0) Rz(gamma) Ry(perp_mo)
    Rx(alpha + zero_mid + e_alpha) Rz(perp_mi) Ry(beta + zero_in + e_beta)``.
    Mounting: ``C_b_k = expm(-[theta4 x])``, ``C_d_k = expm(-[lambda4 x])``.
Sensor models
    ``N_a = T_a f_b + b_a``, ``N_g = T_g w_d + b_g = M_g w_b + b_g`` with ``M_g = T_g C_d_b``;
    ``T = [[1+dKx,0,0],[yx,1+dKy,0],[zx,zy,1+dKz]]``. A triad's parameter vector is
    ``[dKx, dKy, dKz, yx, zx, zy, bx, by, bz]``.
Units
    SI inside (m/s^2, rad/s, rad, s). g, deg/h, arcsec and arcmin appear only at the edges
    (documents, tables, CLI flags), through the named constants of ``sysid.units``. In
    documents accelerometer biases are in units of the local g (``bias_g``), gyro biases in
    deg/h. Outputs are pulse increments: accelerometer K_a pulses per second per g, gyro K_g
    pulses per arcsec; ``N = pulses / (K * duration)``.
Time base
    ``t_s`` is each sample's end time in seconds, strictly increasing; a sample's pulses are
    counted over the interval since the previous sample.
Noise
    White noise is given as a density (SI unit times sqrt(s)); the paper's figures are the
    sigma of one position's mean (``NoiseSpec.position_sigma``). Estimators use the densities
    stated in a session's sidecar when present, else the within-segment scatter.
"""

from sysid.estimators import make_estimator, restore_estimator
from sysid.io.calibration import Calibration, format_table
from sysid.model.chunk import Chunk, SessionMeta
from sysid.model.errors import SessionError
from sysid.model.plans import Plan, check_plan, load_plan
from sysid.model.sensors import ImuModel, ImuPrior, PulseScale, TriadModel, TriadPrior
from sysid.model.turntable import Turntable, TurntableErrors
from sysid.stream.simulate import (
    NoiseSpec,
    SimConfig,
    Simulator,
    paper2018_simulator,
    paper2018_truth,
)
from sysid.stream.source import open_stream

__version__ = "0.1.0"

__all__ = ["Calibration", "Chunk", "ImuModel", "ImuPrior", "NoiseSpec", "Plan", "PulseScale",
           "SessionError", "SessionMeta", "SimConfig", "Simulator", "TriadModel", "TriadPrior",
           "Turntable", "TurntableErrors", "check_plan", "format_table", "load_plan",
           "make_estimator", "open_stream", "paper2018_simulator", "paper2018_truth",
           "restore_estimator"]
