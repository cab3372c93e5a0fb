"""A rotation sequence as the systematic estimators see it: the raw stream cut into rests (the
IMU still) and the motions between them, in SI increments, and the problem they pose: one
residual per rest and one per motion (``sysid.model.strapdown``) in the calibration p and the
rests' attitudes.

Rests are the stream's ``static`` samples: a sysid session labels them (its dwells), and an
unlabelled log gets them from the static-interval detector (``sysid.fieldlogs.detect``) before
it reaches an estimator. Rate runs and moves are motions. Samples before the first rest and
after the last one are not used (no zero velocity ties them); their time is reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sysid.model.chunk import STATIC, Chunk, SessionMeta
from sysid.model.earth import earth_rate_n
from sysid.model.errors import CalibrationError
from sysid.model.frames import Array, exp_so3
from sysid.model.strapdown import (
    Layout,
    Raw,
    Residual,
    Rounding,
    compensate,
    integrate,
    motion_residual,
    rate_derivative,
    rest_residual,
)
from sysid.model.units import DEG


@dataclass
class Run:
    """Consecutive ready samples of one kind (``rest`` or ``motion``); ``closes``: the piece it
    belongs to ends with it; ``segment``: the session segment of a rest (-1 for motions)."""

    kind: str
    raw: Raw
    closes: bool
    segment: int = -1


@dataclass
class Piece:
    """A whole rest or motion: its samples and where it lies in the stream (s)."""

    kind: str
    raw: Raw
    t_start_s: float
    t_end_s: float
    segment: int = -1


class RestMotionStream:
    """Cuts a stream of chunks into runs of rest and motion samples in SI increments.

    One sample is held back until the next arrives, so that the raw rate's derivative (the
    lever-arm term) is a central difference across chunk boundaries; ``finish()`` releases it.
    """

    def __init__(self, meta: SessionMeta) -> None:
        self.meta = meta
        self._k_acc = meta.scale.accel_pulses_per_mps2_s(meta.gravity_mps2)
        self._k_gyro = meta.scale.gyro_pulses_per_rad()
        self._dt0 = 1.0 / meta.sample_rate_hz
        self._held: dict[str, Array] | None = None
        self._before: tuple[Array, float] | None = None  # (rate, time) before the held one
        self._t_last: float | None = None
        self._kind: str | None = None
        self._segment = -1

    def _arrays(self, chunk: Chunk) -> dict[str, Array]:
        t = np.asarray(chunk.t_s, float)
        prev = self._t_last if self._t_last is not None else t[0] - self._dt0
        dt = np.diff(t, prepend=prev)
        self._t_last = float(t[-1])
        return {"t": t, "dt": dt, "dtheta": chunk.gyro / self._k_gyro,
                "dv": chunk.acc / self._k_acc, "rest": chunk.mode == STATIC,
                "segment": np.asarray(chunk.segment)}

    def update(self, chunk: Chunk) -> list[Run]:
        if not len(chunk):
            return []
        new = self._arrays(chunk)
        cur = new if self._held is None else {k: np.concatenate([self._held[k], v])
                                             for k, v in new.items()}
        self._held = {k: v[-1:] for k, v in cur.items()}
        return self._release(cur, len(cur["t"]) - 1, final=False)

    def finish(self) -> list[Run]:
        if self._held is None:
            return []
        cur, self._held = self._held, None
        return self._release(cur, 1, final=True)

    def _release(self, cur: dict[str, Array], m: int, final: bool) -> list[Run]:
        """Runs of the first m samples of ``cur``; the sample after them, when not
        ``final``, is ``cur``'s (m+1)-th: it gives the last sample's central difference and,
        where its kind differs, closes the last run at once."""
        if m <= 0:
            return []
        w = cur["dtheta"] / cur["dt"][:, None]
        t = cur["t"]
        dw = rate_derivative(w[:m], t[:m], self._before, None if final else (w[m], t[m]))
        self._before = (w[m - 1], float(t[m - 1]))
        raw = Raw(cur["dtheta"][:m], cur["dv"][:m], cur["dt"][:m], dw)
        rest, seg = cur["rest"], cur["segment"]
        cuts = np.flatnonzero(np.diff(rest[:m].astype(np.int8))) + 1
        bounds = [0, *cuts.tolist(), m]
        runs: list[Run] = []
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            kind = "rest" if rest[a] else "motion"
            if self._kind is not None and kind != self._kind:  # a piece left open before
                runs.append(Run(self._kind, raw[a:a], True, self._segment))
            self._kind = kind
            self._segment = int(seg[a]) if kind == "rest" else -1
            runs.append(Run(kind, raw[a:b], False, self._segment))
            if b < m:
                runs[-1].closes, self._kind = True, None
        if final or bool(rest[m]) != (self._kind == "rest"):
            runs[-1].closes, self._kind = True, None
        return runs


@dataclass
class Sequence:
    """Rests and the motions between them: ``motions[k]`` runs from ``rests[k]`` to
    ``rests[k + 1]``; ``unused_s``: the time before the first rest; ``trailing``: a motion
    after the last rest (no rest closes it yet)."""

    rests: list[Piece] = field(default_factory=list)
    motions: list[Piece] = field(default_factory=list)
    unused_s: float = 0.0
    trailing: Piece | None = None
    _open: list[Raw] = field(default_factory=list)
    _t: float = 0.0

    def add(self, run: Run) -> Piece | None:
        """Append a run; return the piece it completes (a rest or a motion), if any."""
        if len(run.raw):
            self._open.append(run.raw)
        if not run.closes:
            return None
        raw = concat_raw(self._open) if self._open else None
        self._open = []
        if raw is None or not len(raw):
            return None
        t0, self._t = self._t, self._t + float(raw.dt_s.sum())
        piece = Piece(run.kind, raw, t0, self._t, run.segment)
        if piece.kind == "motion":
            if self.rests:
                self.trailing = piece
            else:
                self.unused_s += piece.t_end_s - piece.t_start_s
            return piece
        if self.trailing is not None:
            self.motions.append(self.trailing)
            self.trailing = None
        elif self.rests:  # two rests back to back (another segment, no move): one attitude
            last = self.rests.pop()
            piece = Piece("rest", concat_raw([last.raw, raw]), last.t_start_s, piece.t_end_s,
                          last.segment)
        self.rests.append(piece)
        return piece

    @property
    def trailing_s(self) -> float:
        """Time after the last rest (a motion no rest closes)."""
        p = self.trailing
        return p.t_end_s - p.t_start_s if p is not None else 0.0


def rest_sample(raw: Raw) -> Raw:
    """A rest's samples as one: the sums of the increments over the whole duration. The
    residual of a rest needs only the means; its quadratic term then takes the square of the
    mean instead of the mean square, which differs by the noise variance times ka2 (1e-12
    m/s^2 at 30 ug/g^2)."""
    return Raw(raw.dtheta.sum(axis=0)[None], raw.dv.sum(axis=0)[None],
               np.array([raw.dt_s.sum()]), np.zeros((1, 3)))


def concat_raw(parts: list[Raw]) -> Raw:
    return Raw(*(np.concatenate([getattr(p, f) for p in parts])
                 for f in ("dtheta", "dv", "dt_s", "dw_dt")))


@dataclass(frozen=True)
class Site:
    """Where the rotation sequence ran: gravity in n (m/s^2, (3,)), the Earth rate in n
    (rad/s, (3,)), the white-noise densities per axis: ARW rad/sqrt(s), VRW m/s/sqrt(s),
    shape (3,), and the counters' rounding when the outputs are whole pulses (None: not)."""

    gravity_n: Array
    w_ie_n: Array
    arw: Array
    vrw: Array
    rounding: Rounding | None = None

    @classmethod
    def of(cls, meta: SessionMeta, arw: Array, vrw: Array, quantised: bool = False) -> Site:
        rounding = Rounding(1.0 / meta.scale.gyro_pulses_per_rad(),
                            1.0 / meta.scale.accel_pulses_per_mps2_s(meta.gravity_mps2)) \
            if quantised else None
        return cls(np.array([0.0, 0.0, -meta.gravity_mps2]),
                   earth_rate_n(meta.latitude_deg * DEG), np.asarray(arw, float),
                   np.asarray(vrw, float), rounding)


def align(raw: Raw, p: Array, layout: Layout, site: Site) -> Array:
    """Coarse alignment C_n_b on a rest: up from the mean specific force, north from the
    horizontal part of the mean rate (where the gyro resolves the Earth rate above its noise
    and bias, else the heading is that of body x: it only enters through the Earth rate)."""
    c = compensate(p, rest_sample(raw), layout, at_rest=True)
    T = float(raw.dt_s.sum())
    up = c.f_b[0].copy()
    up /= np.linalg.norm(up)
    w = c.phi.sum(axis=0) / T
    north = w - (w @ up) * up
    w_h = np.linalg.norm(site.w_ie_n[:2])
    noise = float(np.max(site.arw)) / np.sqrt(T)
    if np.linalg.norm(north) < 0.5 * w_h or noise > 0.1 * w_h:
        x = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        north = np.cross(up, x)
    north /= np.linalg.norm(north)
    east = np.cross(north, up)
    return np.column_stack([east, north, up]).T


@dataclass
class Problem:
    """The rests and motions of a sequence with their residuals (``residuals``)."""

    seq: Sequence
    layout: Layout
    site: Site

    def initial_attitudes(self, p: Array) -> list[Array]:
        """The rests' attitudes C_n_b: the first aligned, the others carried through the
        motions with calibration p."""
        if not self.seq.rests:
            raise CalibrationError("systematic: no rest in the stream")
        C = [align(self.seq.rests[0].raw, p, self.layout, self.site)]
        for k in range(len(self.seq.motions)):
            C.append(self.carry(k, p, C[-1]))
        return C

    def carry(self, k: int, p: Array, C_k: Array) -> Array:
        """Rest k + 1's attitude carried through motion k from rest k's, C_n_b."""
        raw = self.seq.motions[k].raw
        it = integrate(compensate(p, raw, self.layout), C_k, self.site.w_ie_n, raw.dt_s)
        return it.E_end @ C_k @ it.A_end

    def rest(self, k: int, p: Array, C_k: Array) -> Residual:
        raw = rest_sample(self.seq.rests[k].raw)
        return rest_residual(compensate(p, raw, self.layout, at_rest=True), raw.dt_s, C_k,
                             self.site.gravity_n, self.site.w_ie_n, self.site.arw,
                             self.site.vrw, self.site.rounding)

    def motion(self, k: int, p: Array, C_k: Array, C_k1: Array) -> Residual:
        raw = self.seq.motions[k].raw
        it = integrate(compensate(p, raw, self.layout), C_k, self.site.w_ie_n, raw.dt_s,
                       self.site.arw, self.site.vrw, self.site.rounding)
        return motion_residual(it, C_k, C_k1, self.site.gravity_n)

    @property
    def boundaries(self) -> int:
        """Counter fractions the unknowns carry: one per end of every rest (6 numbers each),
        none for unquantised outputs."""
        return 2 * len(self.seq.rests) if self.site.rounding is not None else 0

    def require_determined(self, p: Array, C: list[Array], what: str) -> None:
        """Refuse (``CalibrationError`` naming them) what the sequence does not determine."""
        determined_inverse(normal_equations(self, p, C)[0], what,
                           unknown_names(self.layout, len(C), self.boundaries))

    def residuals(self, p: Array, C: list[Array]) -> list[tuple[Residual, tuple[int, ...],
                                                                tuple[int, int]]]:
        """Every residual with the rests it ties (rest k: (k,); motion k: (k, k + 1)) and the
        counter fractions at its two ends (rest k: 2k, 2k + 1; motion k: 2k + 1, 2k + 2)."""
        out: list[tuple[Residual, tuple[int, ...], tuple[int, int]]] = [
            (self.rest(k, p, C[k]), (k,), (2 * k, 2 * k + 1))
            for k in range(len(self.seq.rests))]
        out += [(self.motion(k, p, C[k], C[k + 1]), (k, k + 1), (2 * k + 1, 2 * k + 2))
                for k in range(len(self.seq.motions))]
        return out


#: a direction of the unknowns with less than this fraction of the best-determined one's
#: information (normalised normal matrix) is not determined by the sequence
UNSEEN_EIGENVALUE = 1e-12


def normal_equations(problem: Problem, p: Array, C: list[Array],
                     q: Array | None = None) -> tuple[Array, Array, float, int]:
    """(J^T J, J^T r, chi2, residual count) of the whitened residuals at (p, C) and the
    counter fractions q ((B, 6) pulses, ``Problem.boundaries``; zero when None), their prior
    N(0, 1/12) included (its rows count as residuals)."""
    P, K, B = len(p), len(C), problem.boundaries
    q = np.zeros((B, 6)) if q is None else q
    n = P + 3 * K + 6 * B
    N, g = np.zeros((n, n)), np.zeros(n)
    chi2, m = 0.0, 0
    for res, rests, ends in problem.residuals(p, C):
        r, Jp, Ja, Jq = whiten(res)
        J = np.zeros((len(r), n))
        J[:, :P] = Jp
        for k, Jk in zip(rests, Ja, strict=True):
            J[:, P + 3 * k:P + 3 * k + 3] = Jk
        if B:
            for b, Jb in zip(ends, Jq, strict=True):
                c = P + 3 * K + 6 * b
                J[:, c:c + 6] = Jb
                r = r + Jb @ q[b]
        N += J.T @ J
        g += J.T @ r
        chi2 += float(r @ r)
        m += len(r)
    if B:  # the prior: sqrt(12) q ~ N(0, 1)
        w = 1.0 / Rounding.VARIANCE
        N[P + 3 * K:, P + 3 * K:] += w * np.eye(6 * B)
        g[P + 3 * K:] += w * q.ravel()
        chi2 += w * float(np.sum(q**2))
        m += 6 * B
    return N, g, chi2, m


def unknown_names(layout: Layout, rests: int, boundaries: int = 0) -> list[str]:
    """A name per unknown: the calibration's, each rest's attitude correction, each counter
    fraction."""
    return layout.names() + [f"rest {k + 1} attitude {a}" for k in range(rests)
                             for a in "xyz"] + [
        f"counter fraction {b + 1} {s}" for b in range(boundaries)
        for s in ("gyro x", "gyro y", "gyro z", "accel x", "accel y", "accel z")]


def determined_inverse(N: Array, what: str, names: list[str]) -> Array:
    """N^-1, refused when the sequence leaves a direction of the unknowns unseen: the
    refusal names the unknowns that direction is made of (``names``, one per unknown)."""
    d = np.sqrt(np.diag(N))
    d = np.where(d > 0, d, 1.0)
    Ns = N / np.outer(d, d)
    try:  # Cholesky first: eigh costs 10-100x more (the batch fit inverts once an iteration)
        Li = np.linalg.inv(np.linalg.cholesky(Ns))
        inv = Li.T @ Li
        # the condition number is at most n trace(Ns^-1) (Ns has a unit diagonal)
        if len(Ns) * np.trace(inv) < 1.0 / UNSEEN_EIGENVALUE:
            return inv / np.outer(d, d)
    except np.linalg.LinAlgError:  # not positive definite: the eigenvalues name why
        pass
    w, V = np.linalg.eigh(Ns)
    weak = w <= w[-1] * UNSEEN_EIGENVALUE
    if np.any(weak):
        involved = np.max(np.abs(V[:, weak]), axis=1) > 0.3
        listed = [n for n, k in zip(names, involved, strict=True) if k]
        raise CalibrationError(
            f"{what}: the sequence does not determine {', '.join(listed[:8])}"
            f"{' and more' if len(listed) > 8 else ''} (normal matrix condition "
            f"{w[-1] / max(w[0], 1e-300):.2g}): leave out the extras it cannot see, or use a "
            "sequence that turns about more axes")
    return (V / w) @ V.T / np.outer(d, d)


def whiten(res: Residual) -> tuple[Array, Array, tuple[Array, ...], tuple[Array, ...]]:
    """The residual and its Jacobians (p, attitudes, counter fractions) multiplied by L^-1,
    cov = L L^T."""
    L = np.linalg.cholesky(res.cov)
    Li = np.linalg.inv(L)
    return (Li @ res.r, Li @ res.J_p, tuple(Li @ J for J in res.J_att),
            tuple(Li @ J for J in res.J_q) if res.J_q is not None else ())


def retract(C: list[Array], psi: Array) -> list[Array]:
    """The attitudes moved by left perturbations psi (rad, in n), shape (3 K,)."""
    return [exp_so3(psi[3 * k:3 * k + 3]) @ Ck for k, Ck in enumerate(C)]


def sequence_summary(seq: Sequence) -> dict[str, Any]:
    """What the sequence held, for the document's diagnostics."""
    return {"rests": len(seq.rests), "motions": len(seq.motions),
            "rest_s": round(sum(r.t_end_s - r.t_start_s for r in seq.rests), 3),
            "motion_s": round(sum(m.t_end_s - m.t_start_s for m in seq.motions), 3),
            "unused_s": round(seq.unused_s + seq.trailing_s, 3)}
