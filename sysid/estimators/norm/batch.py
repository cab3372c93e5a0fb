"""Batch calibration from per-segment statistics: ``norm-linear`` (the paper as printed),
``norm-exact`` (exact algebraic solution, maximum-likelihood refinement, exact unification) and
``traditional`` (multi-position least squares trusting the commanded attitudes).

``calibrate_segments`` is the solver; ``BatchEstimator`` wraps it in the streaming protocol.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from sysid.estimators.base import SegmentStreamMixin
from sysid.estimators.norm.triad import fit_norm_exact, fit_norm_linear, fit_traditional
from sysid.estimators.shared import unify
from sysid.estimators.shared.body import (
    check_unification,
    choose_unification,
    set_body,
    unify_segments,
)
from sysid.estimators.shared.fitcheck import chi2_check, pooled_noise_dof, scaled_covariance
from sysid.estimators.shared.noise import (
    check_noise_source,
    noise_diagnostics,
    noise_for,
    noise_or_reason,
    unknown_noise,
)
from sysid.estimators.shared.partial import nan_calibration
from sysid.estimators.shared.triadfit import TriadFit
from sysid.io.calibration import M_INDEX, M_KEYS, Calibration, FitCheck
from sysid.model.chunk import RATE, STATIC, SessionMeta
from sysid.model.earth import earth_rate_n, rate_norm
from sysid.model.errors import CalibrationError, ConfigError
from sysid.model.frames import Array, log_so3, lower_times_rotation
from sysid.model.sensors import TriadModel
from sysid.model.turntable import Turntable, ideal_outer_axis_k, ideal_up_k
from sysid.stream.segments import NoiseEstimate, SegmentArrays, SegmentStats

BATCH_METHODS = ("norm-exact", "norm-linear", "traditional")


def _scaled(fit: TriadFit, check: FitCheck) -> TriadFit:
    return replace(fit, covariance=scaled_covariance(fit.covariance, check))


def _rate_r0(seg: SegmentArrays, meta: SessionMeta) -> Array:
    return rate_norm(seg.rate, meta.latitude_rad)


def fit_triads(seg: SegmentArrays, meta: SessionMeta, method: str) -> tuple[TriadFit, TriadFit]:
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


def _each_triad(seg: SegmentArrays, meta: SessionMeta, method: str, nm: NoiseEstimate,
                diag: dict[str, Any]) -> Calibration:
    """The provisional estimate while one triad's data are still missing: each triad that its
    own segments determine (the accelerometer from the dwells, before any rate run), NaN and
    the reason for the other and for the body frame."""
    st, rt = seg.select(seg.mode == STATIC), seg.select(seg.mode == RATE)
    fit = fit_norm_exact if method == "norm-exact" else fit_norm_linear
    fits: dict[str, TriadFit] = {}
    why: dict[str, str] = {}
    for name, sensor, x, r0, var, dof in (
            ("accel", "accelerometer", st.acc, np.full(len(st), meta.gravity_mps2), st.acc_var,
             nm.acc_dof),
            ("gyro", "gyro", rt.gyro, _rate_r0(rt, meta), rt.gyro_var, nm.gyro_dof)):
        if name == "gyro" and len(rt) == 0:
            why[name] = ("the session has no rate runs so far (the gyro norm observation needs "
                         "the outer axis turning)")
            continue
        try:
            f = fit(x, r0, var)
        except CalibrationError as exc:
            why[name] = f"{sensor}: {exc}"
            continue
        diag[f"{name}_fit"] = chi2_check(f, dof)
        fits[name] = _scaled(f, diag[f"{name}_fit"])
    if not fits:
        return nan_calibration(method, meta, diag, why)
    accel, gyro = (fits[n].model if n in fits else TriadModel.unknown() for n in ("accel", "gyro"))
    cal = Calibration(method, accel, gyro, gravity_mps2=meta.gravity_mps2, diagnostics=diag)
    for name, f in fits.items():
        cal.set_triad_sigma(name, f.covariance)
    cal.set_unobservable({**why, "body": "needs both triads"})
    return cal


def calibrate_segments(segments: list[SegmentStats], meta: SessionMeta,
                       method: str = "norm-exact", unification: str = "auto",
                       noise: str = "auto", partial: bool = False,
                       body: bool = True) -> Calibration:
    """Calibrate from segment statistics. Raises CalibrationError with the reason when the data
    cannot give the calibration; with ``partial=True`` it returns NaN for what cannot be
    estimated yet and says why in ``diagnostics['unobservable']``. ``body=False`` skips the
    frame unification (the body-frame values stay NaN), for cheap intermediate estimates."""
    if method not in BATCH_METHODS:
        raise ConfigError(f"method must be one of {BATCH_METHODS}, got {method!r}")
    nm = noise_for(segments, meta, noise) if not partial else \
        noise_or_reason(segments, meta, noise)[0] or unknown_noise()
    seg = SegmentArrays.from_stats(segments, meta, nm)
    diag: dict[str, Any] = {
        "segments": {"static": int(np.sum(seg.mode == STATIC)),
                     "rate": int(np.sum(seg.mode == RATE))},
        "noise": noise_diagnostics(nm, meta),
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
        fa, fg = fit_triads(seg, meta, method)
    except CalibrationError:
        if not partial:
            raise
        return _each_triad(seg, meta, method, nm, diag)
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
    together; its residuals carry both triads' noise, so with the noise estimated from the data
    its F-test takes the two estimates' degrees of freedom pooled by their shares of the
    residual variance, ``fitcheck.pooled_noise_dof``) tests the noise model far more sharply
    than a triad's own positions - 9: a bias
    that drifts through the session is mostly absorbed by the triad's parameters, so its own
    Birge ratio understates the harm. When this test fails, neither triad's sigmas are trusted:
    both are scaled by at least its Birge ratio, and so is C_d_b."""
    shares = u.diagnostics["noise_shares"]
    noise_dof = pooled_noise_dof([shares["accel"], shares["gyro"]], [nm.acc_dof, nm.gyro_dof])
    check = chi2_check(u.diagnostics["fit"], noise_dof)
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
            raise ConfigError(f"method must be one of {BATCH_METHODS}, got {self.method!r}")
        check_noise_source(self.noise)
        check_unification(self.unification)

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
        """``calibrate_segments`` on the completed segments, solved once per segment completed
        (``_solve_once``)."""
        o = self.options

        def solve() -> Calibration:
            return calibrate_segments(self._segments, self.meta, o.method, o.unification,
                                      o.noise, partial=partial, body=body)

        return self._solve_once((body, partial), solve)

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
