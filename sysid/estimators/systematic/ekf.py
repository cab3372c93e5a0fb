"""``systematic-ekf``: a navigation-error-state Kalman filter through the stream (the form of
PSINS ``sysclbt``), with zero-velocity updates at rest through filterpy.

Error state x = [psi (3, rad: C_n_b = exp([psi x]) C_hat, in n), dv (3, m/s: v - v_hat, in
n), dp (P: p - p_hat)]. The nominal solution integrates the stream with the current
calibration p_hat; every ``block_samples`` samples the error state moves by the interval's
first-order model and its white-noise covariance (``sysid.model.strapdown.integrate``: the
same model the batch fit and the graph use), and at rest the velocity is observed to be zero.
In the live pass psi and dv go back into the nominal solution after every update, and dp
into p_hat never within a pass: a pass is linearised about one calibration (feeding back an
early, poorly determined dp moves the next motion's linearisation point away from the truth,
and its second-order terms then exceed the noise). The first rest aligns the filter and is
then filtered itself.

The live pass linearises about the calibration it starts from (none: the nominal sensor), so
at the end of the stream the filter runs ``passes - 1`` more times over the stored rests and
motions, each linearised about the previous pass's estimate with the broad prior: a
Gauss-Newton iteration each (as PSINS ``sysclbt`` iterates). Those passes feed nothing back:
their nominal solution, carried with a calibration already within a few sigmas, stays where
the first-order model holds, while feeding back the estimate of the moment would follow the
transients of poorly determined parameters (a tilt traded for a horizontal bias at the first
rest, up to the prior's 1e-2 rad), whose second-order terms exceed the noise.

The estimate after each rest is p_hat with the filter's covariance of dp; a parameter whose
sigma is still above ``base.UNSEEN_FRACTION`` of its prior is reported unobservable (NaN).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from sysid.estimators.shared.fitcheck import chi2_check
from sysid.estimators.systematic.base import (
    ATTITUDE_PRIOR_RAD,
    Chi2,
    SystematicStream,
    prior_sigma,
)
from sysid.estimators.systematic.result import calibration_from
from sysid.estimators.systematic.sequence import (
    Run,
    Site,
    align,
    concat_raw,
    rest_sample,
    sequence_summary,
)
from sysid.io.calibration import JOINT_FIT_KEY, Calibration, TriadModel
from sysid.model.chunk import SessionMeta
from sysid.model.errors import ConfigError
from sysid.model.frames import Array, exp_so3
from sysid.model.strapdown import Interval, Raw, Rounding, compensate, integrate, rest_residual
from sysid.stream.segments import SegmentStats

#: Zero-velocity measurement noise at the end of a motion, m/s: far below the VRW over a
#: block, so the velocity is as exactly zero as the batch fit takes it.
ZUPT_SIGMA_MPS = 1e-6


class SystematicEkfEstimator(SystematicStream):
    """The filter in the streaming protocol; ``block_s``: time per propagation along a
    motion, s; ``passes``: passes over the stream (the live one and ``passes - 1`` at the
    end)."""

    name = "systematic-ekf"

    def __init__(self, meta: SessionMeta, extras: tuple[str, ...] | list[str] = (),
                 noise: str = "auto", block_s: float = 2.0, passes: int = 3) -> None:
        super().__init__(meta, extras, noise)
        if not block_s > 0 or int(passes) < 1:
            raise ConfigError(f"{self.name}: block_s must be > 0 and passes >= 1, got "
                              f"{block_s!r} and {passes!r}")
        self.block_s, self.passes = float(block_s), int(passes)
        self.block_samples = max(1, int(round(block_s * meta.sample_rate_hz)))
        P = self.layout.size
        self._prior = prior_sigma(self.layout)
        self._pending: list[Run] = []  # runs before the filter starts (the first rest)
        self._site: Site | None = None
        self.passes_done = 0
        self._reset(np.zeros(P))

    def _layout_state(self, rounded: bool) -> None:
        """The error state: psi (3), dv (3), for whole pulses the counter fractions at the
        current piece's (rest's or motion's) start and end (6 + 6, pulses: ``Rounding``),
        then dp; the filter holds it divided by ``_scale`` (its prior sigma, 1 m/s for dv):
        parameters spread over eight decades would otherwise lose the Joseph form's precision
        in P. Fractions inside a piece are left out: along a motion the blocks' cancel (up to
        one sample's turn), and a rest is one update."""
        P = self.layout.size
        self._q = 6 if rounded else None  # where the fractions start
        self._ip = 18 if rounded else 6  # where dp starts
        fractions = np.full(12, np.sqrt(Rounding.VARIANCE)) if rounded else np.zeros(0)
        self._scale = np.concatenate([ATTITUDE_PRIOR_RAD, np.ones(3), fractions, self._prior])
        self.kf = ExtendedKalmanFilter(dim_x=self._ip + P, dim_z=3)
        self._H_v = np.zeros((3, self._ip + P))
        self._H_v[:, 3:6] = np.eye(3)

    def _reset(self, p_hat: Array) -> None:
        """A new pass from calibration p_hat: not started until the first rest aligns it."""
        self.p_hat = np.array(p_hat, float)
        self.C_hat: Array | None = None
        self.v_hat = np.zeros(3)
        self._left: Raw | None = None  # samples short of a block, of the current kind
        self._nis, self._dims, self._rests_done = 0.0, 0, 0
        self._moving = False
        self._pieces = 0  # pieces begun this pass (rests and motions)

    # -- stream ---------------------------------------------------------------------------
    def on_run(self, run: Run) -> None:
        if self.C_hat is None:
            self._pending.append(run)
            if run.kind == "rest" and run.closes and self.sequence.rests:
                self._start()
            return
        self._step(run)

    def _start(self) -> None:
        """Align on the first rest, then filter it: its runs since it began (the samples
        before it are unused: no rest ties them)."""
        runs, self._pending = self._pending, []
        k = max((i + 1 for i, r in enumerate(runs) if r.kind != "rest"), default=0)
        self._site = self.site()
        self._align(concat_raw([r.raw for r in runs[k:]]))
        for r in runs[k:]:
            self._step(r)

    def _align(self, rest: Raw) -> None:
        assert self._site is not None
        self._layout_state(self._site.rounding is not None)
        self.C_hat = align(rest, self.p_hat, self.layout, self._site)
        P0 = np.eye(self.kf.dim_x)
        P0[3:6, 3:6] = 0.0  # at rest: no velocity
        self.kf.x = np.zeros(self.kf.dim_x)
        self.kf.P = P0

    def finish(self) -> list[SegmentStats]:
        done = super().finish()
        seq = self.sequence
        while self.passes_done < self.passes - 1 and self.C_hat is not None and seq.motions:
            self._site = self.site()  # the noise from every segment, not the first rest's
            self._reset(self._p_estimate())
            self._align(seq.rests[0].raw)
            for k, rest in enumerate(seq.rests):
                self._step(Run("rest", rest.raw, True, rest.segment))
                if k < len(seq.motions):
                    self._step(Run("motion", seq.motions[k].raw, True))
            self.passes_done += 1
        return done

    def _step(self, run: Run) -> None:
        """A run: a motion's samples propagate in blocks of ``block_s`` as they come; a rest
        is one update when it closes (its blocks' sums would share counter fractions)."""
        raw = run.raw if self._left is None else concat_raw([self._left, run.raw])
        self._left = None
        if run.kind == "rest":
            if run.closes:
                self._rest(raw)
                self._rests_done += 1
            else:
                self._left = raw
            return
        n, b = len(raw), self.block_samples
        end = n if run.closes else n - n % b
        for a in range(0, end, b):
            self._motion_block(raw[a:min(a + b, end)], last=run.closes and a + b >= end)
        if end < n:
            self._left = raw[end:]

    def _interval(self, raw: Raw, at_rest: bool) -> Interval:
        assert self.C_hat is not None and self._site is not None
        site = self._site
        return integrate(compensate(self.p_hat, raw, self.layout, at_rest), self.C_hat,
                         site.w_ie_n, raw.dt_s, site.arw, site.vrw, site.rounding)

    def _predict(self, F: Array, Q: Array) -> None:
        """kf.predict with the transition F and noise Q (SI, full size)."""
        kf, sc = self.kf, self._scale
        kf.F, kf.Q = F * sc[None, :] / sc[:, None], Q / np.outer(sc, sc)
        kf.predict()

    def _piece_starts(self, F: Array, Q: Array, G_start: Array | None) -> None:
        """A new piece: its start fraction is the last one's end fraction (``G_start`` maps
        it into the navigation states, in n)."""
        if self._q is None:
            return
        if self._pieces:
            F[6:12, :] = 0.0
            F[6:12, 12:18] = np.eye(6)
            if G_start is not None:
                F[:6, 12:18] = G_start
        elif G_start is not None:
            F[:6, 6:12] = G_start
        self._pieces += 1

    def _piece_ends(self, F: Array, Q: Array, G_end: Array | None) -> None:
        """The piece's end fraction is new (variance 1/12; ``G_end`` maps it in)."""
        if self._q is None:
            return
        var = Rounding.VARIANCE
        F[12:18, :] = 0.0
        Q[12:18, 12:18] = var * np.eye(6)
        if G_end is not None:
            Q[:6, :6] += var * G_end @ G_end.T
            Q[:6, 12:18] = var * G_end
            Q[12:18, :6] = var * G_end.T

    def _motion_block(self, raw: Raw, last: bool) -> None:
        """Propagate the nominal solution and the error state through a block of a motion."""
        assert self._site is not None and self.C_hat is not None
        kf, it = self.kf, self._interval(raw, at_rest=False)
        self.C_hat = it.E_end @ self.C_hat @ it.A_end
        self.v_hat = self.v_hat + it.dV + self._site.gravity_n * it.duration_s
        ip = self._ip
        F = np.eye(kf.dim_x)
        F[:3, :3] = it.E_end
        F[:3, ip:] = self.C_hat @ it.eps_p
        F[3:6, :3] = it.dV_psi
        F[3:6, ip:] = it.dV_p
        T6 = np.eye(6)
        T6[:3, :3] = self.C_hat
        assert it.cov is not None
        Q = np.zeros_like(F)
        Q[:6, :6] = T6 @ it.cov @ T6.T
        if not self._moving:
            self._piece_starts(F, Q, T6 @ it.q_start if it.q_start is not None else None)
        if last:
            self._piece_ends(F, Q, T6 @ it.q_end if it.q_end is not None else None)
        self._predict(F, Q)
        self._moving = True

    def _rest(self, raw: Raw) -> None:
        """A rest: the velocity the motion left is observed to be zero, then the rest's mean
        specific force and rate against gravity and the Earth rate at its attitude
        (``rest_residual``, as the batch fit takes it; the attitude stays as it is)."""
        assert self._site is not None and self.C_hat is not None
        kf = self.kf
        if self._moving:
            self._update(-self.v_hat, self._H_v, np.eye(3) * ZUPT_SIGMA_MPS**2)
            # the velocity is zero: the nominal's and the error state's
            self.v_hat = np.zeros(3)
            kf.x[3:6] = 0.0
            kf.P[3:6, :] = 0.0
            kf.P[:, 3:6] = 0.0
            self._moving = False
        site, one = self._site, rest_sample(raw)
        res = rest_residual(compensate(self.p_hat, one, self.layout, at_rest=True), one.dt_s,
                            self.C_hat, site.gravity_n, site.w_ie_n, site.arw, site.vrw,
                            site.rounding)
        H = np.zeros((6, kf.dim_x))
        H[:, :3] = res.J_att[0]
        H[:, self._ip:] = res.J_p
        if self._q is not None and res.J_q is not None:
            F, Q = np.eye(kf.dim_x), np.zeros((kf.dim_x,) * 2)
            self._piece_starts(F, Q, None)
            self._piece_ends(F, Q, None)
            self._predict(F, Q)
            H[:, 6:12], H[:, 12:18] = res.J_q
        self._update(-res.r, H, res.cov)

    def _update(self, z: Array, H: Array, R: Array) -> None:
        """A filterpy update, its normalised innovation counted; in the live pass psi and dv
        go back into the nominal solution."""
        assert self.C_hat is not None
        kf = self.kf
        Hs = H * self._scale[None, :]
        kf.update(z, lambda x: Hs, lambda x: Hs @ x, R=R)
        self._nis += float(kf.y @ np.linalg.solve(kf.S, kf.y))
        self._dims += len(z)
        if self.passes_done:
            return
        dx = kf.x[:6] * self._scale[:6]
        self.C_hat = exp_so3(dx[:3]) @ self.C_hat
        self.v_hat = self.v_hat + dx[3:6]
        kf.x[:6] = 0.0

    def _p_estimate(self) -> Array:
        ip = self._ip
        return self.p_hat + self.kf.x[ip:] * self._scale[ip:]

    # -- estimate -------------------------------------------------------------------------
    def estimate(self, body: bool = True) -> Calibration:
        P = self.layout.size
        if self.C_hat is None:
            cal = Calibration(self.name, TriadModel.unknown(), TriadModel.unknown(),
                              gravity_mps2=self.meta.gravity_mps2)
            cal.set_unobservable({"sensors": "no rest completed yet: the filter has not "
                                             "started"})
            return cal
        p = self._p_estimate()
        ip = self._ip
        cov = self.kf.P[ip:, ip:] * np.outer(self._scale[ip:], self._scale[ip:])
        check = chi2_check(Chi2(self._nis, self._dims - P - 3))
        cal = calibration_from(self.name, p, cov * check.scale**2, self.layout,
                               self.meta.gravity_mps2,
                               {JOINT_FIT_KEY: check,
                                "systematic": {"sequence": sequence_summary(self.sequence),
                                               "rests_filtered": self._rests_done,
                                               "passes": 1 + self.passes_done,
                                               "block_s": self.block_s}})
        return self.mark_unseen(cal, cov)


__all__ = ["SystematicEkfEstimator"]
