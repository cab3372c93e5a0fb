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

from importlib import import_module
from typing import Any

__version__ = "0.1.0"

#: The public API, by module. Imported on first use (PEP 562), so that ``import sysid`` and
#: ``sysid --help`` do not pay for numpy, scipy, gtsam or rerun until something needs them.
_API = {
    "sysid.api": ("calibrate", "compare", "show"),
    "sysid.io.calibration": ("Calibration", "format_table"),
    "sysid.estimators": ("make_estimator", "restore_estimator"),
    "sysid.model.sensors": ("ImuModel", "ImuPrior", "PulseScale", "TriadModel", "TriadPrior"),
    "sysid.model.plans": ("Plan", "check_plan", "load_plan"),
    "sysid.stream.simulate": ("NoiseSpec", "SimConfig", "Simulator", "paper2018_simulator",
                              "paper2018_truth"),
    "sysid.stream.source": ("open_stream",),
    "sysid.model.chunk": ("Chunk", "SessionMeta"),
    "sysid.model.errors": ("SessionError", "SysidError"),
    "sysid.model.turntable": ("Turntable", "TurntableErrors"),
}
_HOME = {name: module for module, names in _API.items() for name in names}

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(import_module(_HOME[name]), name)
    raise AttributeError(f"module 'sysid' has no attribute {name!r}")


def __dir__() -> list[str]:
    return [*globals(), *__all__]
