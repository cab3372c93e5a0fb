"""Batch calibration from per-segment statistics: ``norm-linear`` (the paper as printed),
``norm-exact`` (exact algebraic solution, maximum-likelihood refinement, exact unification) and
``traditional`` (multi-position least squares trusting the commanded attitudes).

``calibrate_segments`` is the solver; ``BatchEstimator`` wraps it in the streaming protocol.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol

import numpy as np
from scipy.stats import chi2 as chi2_dist
from scipy.stats import f as f_dist

from sysid.estimators import unify
from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.triad import TriadFit, fit_norm_exact, fit_norm_linear, fit_traditional
from sysid.io.calibration import M_INDEX, M_KEYS, NOISE_WEIGHTS_FINAL, Calibration, FitCheck
from sysid.model.chunk import RATE, STATIC, TURNTABLE_ANGLE_SIGMA_KEY, SessionMeta
from sysid.model.earth import earth_rate_n, rate_norm
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array, log_so3, lower_times_rotation
from sysid.model.sensors import TriadModel, gyro_matrix_jacobians
from sysid.model.turntable import Turntable, ideal_outer_axis_k, ideal_up_k
from sysid.model.units import ARCSEC
from sysid.stream.segments import (
    NoiseEstimate,
    SegmentArrays,
    SegmentStats,
    estimate_jitter,
    estimate_noise,
)

BATCH_METHODS = ("norm-exact", "norm-linear", "traditional")
UNIFICATIONS = ("auto", *unify.VARIANTS)
NOISE_SOURCES = ("auto", "data", "stated")


def check_choices(noise: str, unification: str) -> None:
    """Refuse an unknown noise source or unification variant (an estimator option) with a
    ValueError that lists the choices."""
    if noise not in NOISE_SOURCES:
        raise ValueError(f"noise source must be one of {NOISE_SOURCES}, got {noise!r}")
    if unification not in UNIFICATIONS:
        raise ValueError(f"unification must be one of {UNIFICATIONS}, got {unification!r}")


def noise_for(segments: list[SegmentStats], meta: SessionMeta,
              source: str = "auto") -> NoiseEstimate:
    """The noise model: densities stated in the sidecar (``stated``; ``auto`` prefers them when
    present) or the pooled within-segment scatter (``data``)."""
    if source not in NOISE_SOURCES:
        raise ValueError(f"noise source must be one of {NOISE_SOURCES}, got {source!r}")
    stated = meta.stated_noise
    if source == "stated" and stated is None:
        raise CalibrationError("noise 'stated': the sidecar states no noise densities")
    jitter = estimate_jitter(segments)  # never stated: estimated whichever the source
    if stated is not None and source in ("auto", "stated"):
        # with a jitter the weights change with the data: the filters re-weight at the end
        return replace(NoiseEstimate.from_densities(*stated, meta), jitter_var_s2=jitter,
                       source="stated, jitter from the data" if jitter else "stated")
    noise = estimate_noise(segments, jitter)
    if noise.acc_dof == 0 or noise.gyro_dof == 0:
        raise CalibrationError("noise: segments too short to estimate the noise from the data")
    return noise


#: significance of the noise-model test (each tail); a chi2 in the upper tail scales the sigmas
NOISE_TEST_P = 0.01


class FitStatistic(Protocol):
    @property
    def chi2(self) -> float | None: ...

    @property
    def dof(self) -> int: ...


def chi2_check(fit: FitStatistic, noise_dof: int = 0) -> FitCheck:
    """Do a fit's residuals agree with the noise model? ``fit.chi2`` of the residuals normalised
    by the model's noise, ``fit.dof`` their degrees of freedom (positions - unknowns). Noise
    stated (``noise_dof = 0``) chi2 ~ chi-square(dof); with the noise estimated from the data
    on ``noise_dof`` degrees of freedom, chi2 / dof ~ F(dof, noise_dof). Two-sided test at
    ``NOISE_TEST_P`` per tail. In the upper tail the data scatter more than the model says (a
    drifting bias, unmodelled noise): a warning, and ``scale`` is the Birge ratio
    sqrt(chi2 / dof) by which the sigmas are inflated; otherwise ``scale`` is 1 (scaling
    whenever chi2 > dof would cost 7% of sigma at 5 dof on data that fit)."""
    dof = int(fit.dof)
    chi2 = None if fit.chi2 is None else float(fit.chi2)
    untested = FitCheck(chi2, dof, noise_dof=int(noise_dof))
    if chi2 is None or dof <= 0 or not np.isfinite(chi2):
        return untested
    ratio = chi2 / dof
    p = float(f_dist.sf(ratio, dof, noise_dof) if noise_dof > 0 else chi2_dist.sf(chi2, dof))
    check = replace(untested, p_value=p, consistent=bool(NOISE_TEST_P < p < 1.0 - NOISE_TEST_P))
    if p <= NOISE_TEST_P:
        scale = float(np.sqrt(ratio))
        return replace(check, scale=scale, warning=(
            f"residuals disagree with the noise model: chi2 = {chi2:.3g} for {dof} dof (p = "
            f"{p:.2g}); sigmas scaled by the Birge ratio {scale:.3g}"))
    if p >= 1.0 - NOISE_TEST_P:
        return replace(check, warning=(
            f"residuals smaller than the noise model says: chi2 = {chi2:.3g} for {dof} dof (p = "
            f"{1.0 - p:.2g} low tail); the stated noise may be too large"))
    return check


def _scaled(fit: TriadFit, check: FitCheck) -> TriadFit:
    return replace(fit, covariance=fit.covariance * check.scale ** 2)


def _rate_r0(seg: SegmentArrays, meta: SessionMeta) -> Array:
    return rate_norm(seg.rate, meta.latitude_rad)


def _fit_triads(seg: SegmentArrays, meta: SessionMeta, method: str) -> tuple[TriadFit, TriadFit]:
    st, rt = seg.select(seg.mode == STATIC), seg.select(seg.mode == RATE)
    if len(rt) == 0:
        raise CalibrationError("gyro: the session has no rate runs (the gyro norm observation "
                               "needs the outer axis turning)")
    fit = fit_norm_exact if method == "norm-exact" else fit_norm_linear
    try:
        fa = fit(st.acc, np.full(len(st), meta.gravity_mps2), st.acc_var)
    except CalibrationError as exc:
        raise CalibrationError(f"accelerometer: {exc}") from None
    try:
        fg = fit(rt.gyro, _rate_r0(rt, meta), rt.gyro_var)
    except CalibrationError as exc:
        raise CalibrationError(f"gyro: {exc}") from None
    return fa, fg


def choose_unification(seg: SegmentArrays, method: str, requested: str) -> str:
    """The unification variant for ``method``: the requested one, or for ``auto`` the paper's
    eqs 25-27 for norm-linear and the angle-free variant whenever the rate runs allow it."""
    if requested not in UNIFICATIONS:
        raise ValueError(f"unification must be one of {UNIFICATIONS}, got {requested!r}")
    if requested != "auto":
        return requested
    if method == "norm-linear":
        return "table2-linear"
    return "angle-free" if unify.angle_free_axes_ok(seg) else "table2-exact"


def unify_segments(seg: SegmentArrays, meta: SessionMeta, variant: str, accel: TriadFit,
                   gyro: TriadFit) -> unify.Unification:
    """Run one unification variant with the session's gravity, latitude and the turntable
    error sigmas of its sidecar (``unify.TurntableSigma.from_extra``: the angular scatter
    estimated from the dwells when not stated, 5 arcsec zero and perpendicularity errors)."""
    ts = unify.TurntableSigma.from_extra(meta.extra, TURNTABLE_ANGLE_SIGMA_KEY)
    return unify.UNIFIERS[variant](seg, accel, gyro, meta.gravity_mps2, meta.latitude_rad, ts)


def gyro_matrix_sigma(gyro_cov: Array, gyro: TriadModel, C_d_b: Array, cov_C: Array) -> Array:
    """One-sigma of the off-diagonals of M_g = T_g C_d_b (m12 ... m32), treating the triad and
    the rotation as independent (analytic Jacobians, ``sensors.gyro_matrix_jacobians``)."""
    _, dp, dphi = gyro_matrix_jacobians(gyro, C_d_b)
    rows, cols = zip(*M_INDEX, strict=True)
    Jp, Jphi = dp[rows, cols], dphi[rows, cols]  # (6, 9), (6, 3)
    var = np.einsum("ij,jk,ik->i", Jp, gyro_cov, Jp) + np.einsum("ij,jk,ik->i", Jphi, cov_C, Jphi)
    return np.sqrt(np.clip(var, 0.0, None))


def calibrate_segments(segments: list[SegmentStats], meta: SessionMeta,
                       method: str = "norm-exact", unification: str = "auto",
                       noise: str = "auto", partial: bool = False,
                       body: bool = True) -> Calibration:
    """Calibrate from segment statistics. Raises CalibrationError with the reason when the data
    cannot give the calibration; with ``partial=True`` it returns NaN for what cannot be
    estimated yet and says why in ``diagnostics['unobservable']``. ``body=False`` skips the
    frame unification (the body-frame values stay NaN), for cheap intermediate estimates."""
    if method not in BATCH_METHODS:
        raise ValueError(f"method must be one of {BATCH_METHODS}, got {method!r}")
    nm = noise_for(segments, meta, noise) if not partial else _noise_or_nan(segments, meta, noise)
    seg = SegmentArrays.from_stats(segments, meta, nm)
    diag: dict[str, Any] = {
        "segments": {"static": int(np.sum(seg.mode == STATIC)),
                     "rate": int(np.sum(seg.mode == RATE))},
        "noise": {"source": nm.source, "weights": NOISE_WEIGHTS_FINAL,
                  "accel_density_mps2_sqrt_s": _density(nm.acc_var, meta, "acc"),
                  "gyro_density_radps_sqrt_s": _density(nm.gyro_var, meta, "gyro")},
    }
    if method == "traditional":
        try:
            return _traditional(seg, meta, diag)
        except CalibrationError as exc:
            if not partial:
                raise
            return nan_calibration(method, meta, diag, {"sensors": str(exc)})
    unobservable: dict[str, str] = {}
    try:
        fa, fg = _fit_triads(seg, meta, method)
    except CalibrationError as exc:
        if not partial:
            raise
        unobservable["sensors"] = str(exc)
        return nan_calibration(method, meta, diag, unobservable)
    diag["accel_fit"] = chi2_check(fa, nm.acc_dof)
    diag["gyro_fit"] = chi2_check(fg, nm.gyro_dof)
    diag["convergence"] = [replace(f.convergence, solver=f"{what} {f.convergence.solver}")
                           for what, f in (("accelerometer", fa), ("gyro", fg)) if f.convergence]
    fa, fg = _scaled(fa, diag["accel_fit"]), _scaled(fg, diag["gyro_fit"])
    cal = Calibration(method, fa.model, fg.model, gravity_mps2=meta.gravity_mps2,
                      diagnostics=diag)
    cal.set_triad_sigma("accel", fa.covariance)
    cal.set_triad_sigma("gyro", fg.covariance)
    if not body:
        return cal
    try:
        variant = choose_unification(seg, method, unification)
        u = unify_segments(seg, meta, variant, fa, fg)
    except CalibrationError as exc:
        if not partial:
            raise
        unobservable["body"] = str(exc)
        cal.set_unobservable(unobservable)
        return cal
    if "fit" in u.diagnostics:
        fa, fg = _joint_misfit(cal, u, fa, fg, nm)
    set_body(cal, u, fg)
    return cal


def _joint_misfit(cal: Calibration, u: unify.Unification, fa: TriadFit, fg: TriadFit,
                  nm: NoiseEstimate) -> tuple[TriadFit, TriadFit]:
    """The angle-free rotation fit (3 per rate run - 6 dof, accelerometer and gyro outputs
    together) tests the noise model far more sharply than a triad's own positions - 9: a bias
    that drifts through the session is mostly absorbed by the triad's parameters, so its own
    Birge ratio understates the harm. When this test fails, neither triad's sigmas are trusted:
    both are scaled by at least its Birge ratio, and so is C_d_b."""
    check = chi2_check(u.diagnostics["fit"], nm.gyro_dof)
    u.diagnostics["fit"] = check
    k = check.scale
    if k == 1.0:
        return fa, fg
    u.cov_C_d_b = u.cov_C_d_b * k**2
    u.cov_lambda4 = u.cov_lambda4 * k**2
    out = []
    for name, fit in (("accel", fa), ("gyro", fg)):
        own = cal.diagnostics[f"{name}_fit"]
        extra = max(k / own.scale, 1.0)
        cal.diagnostics[f"{name}_fit"] = replace(own, scale=own.scale * extra,
                                                 warning=own.warning or check.warning)
        fit = replace(fit, covariance=fit.covariance * extra**2)
        cal.set_triad_sigma(name, fit.covariance)
        out.append(fit)
    return out[0], out[1]


def set_body(cal: Calibration, u: unify.Unification, fg: TriadFit) -> None:
    """Fill the body-frame values of ``cal`` (M_g = T_g C_d_b, mounting angles, tilt) and their
    sigmas from a unification and the gyro triad fit."""
    cal.theta4, cal.lambda4, cal.outer_tilt_rad = u.theta4, u.lambda4, u.tilt
    cal.gyro_matrix = fg.model.T @ u.C_d_b
    sig_m = gyro_matrix_sigma(fg.covariance, fg.model, u.C_d_b, u.cov_C_d_b)
    cal.sigma.update({f"body.{k}": float(s) for k, s in zip(M_KEYS, sig_m, strict=True)})
    st = np.sqrt(np.clip(np.diag(u.cov_theta4_tilt), 0.0, None))
    sl = np.sqrt(np.clip(np.diag(u.cov_lambda4), 0.0, None))
    for i, a in enumerate("xyz"):
        cal.sigma[f"body.theta4_{a}"] = float(st[i])
        cal.sigma[f"body.lambda4_{a}"] = float(sl[i])
    cal.sigma["body.tilt_x0"], cal.sigma["body.tilt_y0"] = float(st[3]), float(st[4])
    cal.covariance["C_d_b_rotvec"] = u.cov_C_d_b
    cal.diagnostics["unification"] = {"variant": u.variant, "definition": unify.DEFINITION,
                                      **u.diagnostics}
    if u.lever_arm_b_m is not None:
        cal.diagnostics["unification"]["lever_arm_b_m"] = u.lever_arm_b_m.tolist()


def _noise_or_nan(segments: list[SegmentStats], meta: SessionMeta, source: str) -> NoiseEstimate:
    try:
        return noise_for(segments, meta, source)
    except CalibrationError:
        return NoiseEstimate(np.full(3, np.nan), np.full(3, np.nan), 0, 0)


def _density(var_counts2: Array, meta: SessionMeta, sensor: str) -> list[float]:
    dt = 1.0 / meta.sample_rate_hz
    k = (meta.scale.accel_pps_per_g / meta.gravity_mps2 if sensor == "acc"
         else meta.scale.gyro_pulses_per_arcsec / ARCSEC)
    return (np.sqrt(var_counts2) / k / np.sqrt(dt)).tolist()


def nan_calibration(method: str, meta: SessionMeta, diag: dict[str, Any],
                    why: dict[str, str]) -> Calibration:
    """A calibration with every value NaN and the reasons (what -> why) in
    ``diagnostics['unobservable']`` (``Unobservable`` records)."""
    cal = Calibration(method, TriadModel.unknown(), TriadModel.unknown(),
                      gravity_mps2=meta.gravity_mps2, diagnostics=diag)
    cal.set_unobservable(why)
    return cal


def _traditional(seg: SegmentArrays, meta: SessionMeta, diag: dict[str, Any]) -> Calibration:
    """Multi-position least squares on the commanded attitudes, k taken as b (theta4 = 0)."""
    g = meta.gravity_mps2
    st, rt = seg.select(seg.mode == STATIC), seg.select(seg.mode == RATE)
    up = ideal_up_k(st.alpha, st.beta, st.gamma)
    Ma, ba, cov_a, _ = fit_traditional(st.acc, g * up, st.acc_var, lower=True)
    accel = TriadModel.from_T(Ma, ba)
    # gyro: rate runs (outer axis plus the vertical Earth rate) and the dwells (Earth rate)
    w_ie = earth_rate_n(meta.latitude_rad)
    C_n_k = Turntable().C_n_k(st.gamma, st.alpha, st.beta)  # commanded, error-free
    w_static = np.einsum("nji,j->ni", C_n_k, w_ie)
    w_rate = (rt.rate + w_ie[2])[:, None] * ideal_outer_axis_k(rt.alpha, rt.beta)
    u = np.vstack([w_rate, w_static])
    x = np.vstack([rt.gyro, st.gyro])
    v = np.vstack([rt.gyro_var, st.gyro_var])
    Mg, bg, cov_g, _ = fit_traditional(x, u, v, lower=False)
    T_g, C_d_b = lower_times_rotation(Mg)
    gyro = TriadModel.from_T(np.tril(T_g), bg)
    cal = Calibration("traditional", accel, gyro, np.zeros(3), -log_so3(C_d_b), np.zeros(2),
                      Mg, g, diagnostics={**diag, "unification": {
                          "variant": "none (fixture frame taken as body frame)"}})
    cal.set_triad_sigma("accel", _lower_cov(cov_a))
    sig_g = [np.sqrt(np.diag(c)) for c in cov_g]
    gyro_cov = np.diag(np.concatenate([[sig_g[0][0], sig_g[1][1], sig_g[2][2]],
                                       [sig_g[1][0], sig_g[2][0], sig_g[2][1]],
                                       [sig_g[i][3] for i in range(3)]]) ** 2)
    cal.set_triad_sigma("gyro", gyro_cov)
    cal.sigma.update({f"body.{k}": float(sig_g[i][j]) for k, (i, j) in zip(M_KEYS, M_INDEX,
                                                                          strict=True)})
    return cal


def _lower_cov(covs: list[Array]) -> Array:
    """Triad-vector covariance from the per-row covariances of a lower-triangular fit
    (row i has coefficients T[i, :i+1] and b_i)."""
    idx = [[0, 6], [3, 1, 7], [4, 5, 2, 8]]  # vector index of each row's coefficients
    cov = np.zeros((9, 9))
    for rows, c in zip(idx, covs, strict=True):
        cov[np.ix_(rows, rows)] = c
    return cov


@dataclass(frozen=True)
class BatchOptions:
    """The batch estimator's options, validated; in its checkpoints (``to_dict``). method: one
    of ``BATCH_METHODS``; unification: ``UNIFICATIONS`` (``auto`` picks per method,
    ``choose_unification``); noise: ``NOISE_SOURCES``; block_samples: the segment statistics'
    block length."""

    method: str = "norm-exact"
    unification: str = "auto"
    noise: str = "auto"
    block_samples: int = 100

    def __post_init__(self) -> None:
        if self.method not in BATCH_METHODS:
            raise ValueError(f"method must be one of {BATCH_METHODS}, got {self.method!r}")
        check_choices(self.noise, self.unification)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> BatchOptions:
        """From a checkpoint, also one written before the options were typed (flat keys)."""
        if "options" in state:
            return cls(**state["options"])
        return cls(state["method"], state["unification"], state["noise"],
                   state["accumulator"]["block_samples"])


class BatchEstimator(SegmentStreamMixin):
    """The batch solvers in the streaming protocol: ``estimate()`` solves on the segments seen so
    far (plus nothing of the open one: a partial dwell is not a position yet)."""

    def __init__(self, meta: SessionMeta, method: str = "norm-exact", unification: str = "auto",
                 noise: str = "auto", block_samples: int = 100) -> None:
        self.options = BatchOptions(method, unification, noise, int(block_samples))
        self.name = method
        self._init_stream(meta, block_samples)

    def _on_segment(self, seg: SegmentStats) -> None:
        pass  # the batch solver keeps the statistics and solves on demand

    def estimate(self, body: bool = True, partial: bool = True) -> Calibration:
        o = self.options
        return calibrate_segments(self._segments, self.meta, o.method, o.unification, o.noise,
                                  partial=partial, body=body)

    def get_state(self) -> dict[str, Any]:
        from sysid.io.session import meta_to_dict

        return {"estimator": "batch", "method": self.options.method,
                "options": self.options.to_dict(), "meta": meta_to_dict(self.meta),
                **self._stream_state()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> BatchEstimator:
        from sysid.io.session import meta_from_dict

        o = BatchOptions.from_state(state)
        est = cls(meta_from_dict(state["meta"], "<state>"), o.method, o.unification, o.noise,
                  o.block_samples)
        est._restore_stream(state)
        return est
