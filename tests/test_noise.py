"""Noise identification (sysid.analysis.noise, ``sysid noise``): known N, B, K recovered from
simulated rests; a white-only rest leaves B and K unresolved; the shipped Xsens rest."""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from sysid.analysis.noise import C_B, allan_curve, fit_allan, identify_noise, simulate_noise
from sysid.cli.app import main
from sysid.io.exports import noise_figures
from sysid.model.chunk import ACCEL_NOISE_KEY, GYRO_NOISE_KEY, SessionMeta
from sysid.model.sensors import PulseScale

XSENS = Path(__file__).parent / "data" / "xsens-mti"


def _coefficients(N: float, tau_white_to_flicker_s: float, tau_flicker_to_walk_s: float
                  ) -> tuple[float, float, float]:
    """B and K that put the Allan curve's corners at the given tau."""
    B = N / math.sqrt(tau_white_to_flicker_s * C_B)
    return N, B, math.sqrt(3.0 * C_B * B**2 / tau_flicker_to_walk_s)


@pytest.mark.parametrize(("rate_hz", "N", "corners", "seed"),
                         [(50.0, 2e-3, (2.0, 100.0), 0),     # accelerometer-like, m/s^2
                          (50.0, 3e-5, (1.0, 50.0), 10)])    # gyro-like, rad/s
def test_recovers_known_N_B_K(rate_hz: float, N: float, corners: tuple[float, float],
                              seed: int) -> None:
    """40000 s rests, three independent axes; across 12 seeds the worst errors measured were
    0.2 % (N), 1.9 % (B), 12 % (K): the issue's bounds 10 / 20 / 20 % hold."""
    N, B, K = _coefficients(N, *corners)
    rng = np.random.default_rng(seed)
    n = int(40000 * rate_hz)
    x = np.column_stack([simulate_noise(rng, n, rate_hz, N, B, K) for _ in range(3)])
    rep = identify_noise(x, None, rate_hz)
    for ax in rep.accel.axes:
        assert abs(ax.N / N - 1) < 0.10
        assert abs(ax.B / B - 1) < 0.20
        assert abs(ax.K / K - 1) < 0.20
        assert all(ax.resolved.values())
        assert 0 < ax.sigma["N"] < 0.05 * N and 0 < ax.sigma["K"] < 0.5 * K
        c = ax.curve
        assert np.all(c.lo < c.adev) and np.all(c.adev < c.hi)
    assert rep.notes == []


def test_white_noise_only_leaves_B_and_K_unresolved() -> None:
    rng = np.random.default_rng(4)
    rate, N = 200.0, 1e-3
    x = N * math.sqrt(rate) * rng.standard_normal(int(600 * rate))
    ax = fit_allan(allan_curve(x, rate), len(x), rate)
    assert abs(ax.N / N - 1) < 0.01
    assert not ax.resolved["B"] and not ax.resolved["K"]
    # the bounds: what 600 s can exclude, below N at tau = 1 s, yet not zero (measured with
    # the correlated fit, sigma at the bound: B 0.26 N, K 0.07 N per sqrt(s))
    assert 0.1 * N < ax.upper("B") < 0.6 * N and 0.02 * N < ax.upper("K") < 0.2 * N
    assert ax.lower("B") == ax.lower("K") == 0.0


def test_document_is_the_sidecar_and_kalibr_form() -> None:
    rng = np.random.default_rng(2)
    rate = 100.0
    acc = rng.normal(0, 2e-3 * math.sqrt(rate), (20000, 3)) * [1.0, 1.5, 2.0]
    gyr = rng.normal(0, 1e-4 * math.sqrt(rate), (20000, 3))
    rep = identify_noise(acc, gyr, rate)
    doc = json.loads(json.dumps(rep.document()))
    want = math.sqrt(np.mean(np.square([2e-3, 3e-3, 4e-3])))
    assert doc[ACCEL_NOISE_KEY] == pytest.approx(want, rel=0.03)
    assert doc[GYRO_NOISE_KEY] == pytest.approx(1e-4, rel=0.03)
    meta = SessionMeta(45.0, 9.8, rate, PulseScale(), extra=doc)
    assert meta.stated_noise == (doc[ACCEL_NOISE_KEY], doc[GYRO_NOISE_KEY])
    fig = noise_figures(doc)
    assert fig.update_rate_hz == rate and fig.accel_random_walk > 0
    assert len(doc["accel"]["adev"]) == 3 and len(doc["accel"]["tau_s"]) > 8
    assert any("random walk K not resolved" in n for n in doc["notes"])
    raw = identify_noise(acc, gyr, rate, ("counts", "counts"), si=False).document()
    assert ACCEL_NOISE_KEY not in raw  # raw counts never pose as SI densities


def test_bad_input() -> None:
    from sysid.model.errors import CalibrationError

    with pytest.raises(CalibrationError, match="at least 64 samples"):
        allan_curve(np.zeros(10), 100.0)
    with pytest.raises(CalibrationError, match="no noise"):
        allan_curve(np.ones(1000), 100.0)
    with pytest.raises(CalibrationError, match="sample rate"):
        identify_noise(np.zeros((100, 3)), None, 0.0)


@pytest.fixture(scope="module")
def xsens_logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("xsens_noise")
    for name in ("xsens_acc.txt", "xsens_gyro.txt"):
        (tmp / name).write_bytes(gzip.decompress((XSENS / f"{name}.gz").read_bytes()))
    return tmp


def _quiet(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(argv)
    return code, buf.getvalue()


def test_xsens_rest(xsens_logs: Path, monkeypatch) -> None:
    """The Xsens MTi's 51 s initial rest, calibrated to SI by its own calibrate-log document.
    Measured: accel N 7.7e-4 .. 8.1e-4 m/s^2/sqrt(Hz), gyro N 5.6e-4 .. 5.8e-4
    rad/s/sqrt(Hz); 51 s cannot resolve K."""
    acc, gyr, cal = (xsens_logs / n for n in ("xsens_acc.txt", "xsens_gyro.txt", "x.json"))
    assert _quiet(["calibrate-log", "--accel", str(acc), "--gyro", str(gyr), "--counts",
                   "--out", str(cal)])[0] == 0
    monkeypatch.chdir(xsens_logs)  # the noise document lands in the working folder
    code, text = _quiet(["noise", str(acc), "--gyro", str(gyr), "--counts", "--cal", str(cal)])
    assert code == 0, text
    assert "x.json (updated in place" in text
    doc = json.loads((xsens_logs / "xsens_acc.noise.json").read_text())
    assert doc["samples"] == pytest.approx(5145, abs=100)
    assert 7.0e-4 < doc[ACCEL_NOISE_KEY] < 8.8e-4
    assert 5.0e-4 < doc[GYRO_NOISE_KEY] < 6.3e-4
    assert not all(doc["gyro"]["K_resolved"])
    assert all(k > 0 for k in doc["gyro"]["K_upper"])  # the bound where K is unresolved
    assert (xsens_logs / "xsens_acc.allan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = json.loads(cal.read_text())["diagnostics"]["allan_noise"]
    assert stored[GYRO_NOISE_KEY] == doc[GYRO_NOISE_KEY] and "adev" not in stored["gyro"]
    assert _quiet(["export", str(cal), "--format", "kalibr"])[0] == 0
    # calibrate-log --noise FILE carries the figures into a new calibration
    cal2 = xsens_logs / "x2.json"
    code, text = _quiet(["calibrate-log", "--accel", str(acc), "--gyro", str(gyr), "--counts",
                         "--noise", str(xsens_logs / "xsens_acc.noise.json"), "--out",
                         str(cal2)])
    assert code == 0 and "stored as diagnostics.allan_noise" in text
    got = json.loads(cal2.read_text())["diagnostics"]["allan_noise"]
    assert got[GYRO_NOISE_KEY] == doc[GYRO_NOISE_KEY]
    # raw counts without a calibration: figures in counts, no SI sidecar keys
    assert _quiet(["noise", str(acc), "--counts", "--out", str(xsens_logs / "c.json"),
                   "--png", str(xsens_logs / "c.png")])[0] == 0
    assert ACCEL_NOISE_KEY not in json.loads((xsens_logs / "c.json").read_text())
    assert main(["noise", str(acc), "--span", "900:950"]) == 2


def test_calibrate_takes_a_noise_file(tmp_path: Path, capsys) -> None:
    """``sysid calibrate --noise FILE``: the file's densities become the stated noise; the old
    choices still work; a file that is not a noise document is refused."""
    session = tmp_path / "s.csv"
    assert _quiet(["simulate", "--out", str(session)])[0] == 0
    noise = tmp_path / "n.json"
    noise.write_text(json.dumps({"format": "sysid-noise/1", "sample_rate_hz": 100.0,
                                 ACCEL_NOISE_KEY: 1e-3, GYRO_NOISE_KEY: 2e-6}))
    for arg, source, acc in ((str(noise), "stated", 1e-3), ("stated", "stated", None),
                             ("data", "data", None)):
        out = tmp_path / f"c_{source}.json"
        code, text = _quiet(["calibrate", str(session), "--noise", arg, "--out", str(out)])
        assert code == 0, text
        got = json.loads(out.read_text())["diagnostics"]["noise"]
        assert got["source"] == source
        if acc is not None:
            assert got["accel_density_mps2_sqrt_s"] == [acc] * 3
            assert got["gyro_density_radps_sqrt_s"] == [2e-6] * 3
    assert main(["calibrate", str(session), "--noise", str(session.with_suffix(".json"))]) == 2
    assert "expected 'sysid-noise/1'" in capsys.readouterr().err


def test_held_samples_fit_past_the_hump() -> None:
    """An accelerometer sampled at 50 Hz and published at 200 Hz (each value held 4 times, as
    the T265's): the shortest taus bend up; the fit starts two octaves past their peak and
    finds N 4-6 % low (measured over 5 seeds and holds of 2, 4, 8); the model follows the
    well-determined points from there on."""
    rng = np.random.default_rng(8)
    sigma, slow = 0.02, 50.0
    x = np.repeat(sigma * rng.standard_normal(int(600 * slow)), 4)
    ax = fit_allan(allan_curve(x, 200.0), len(x), 200.0)
    assert ax.fit_from_tau_s == pytest.approx(0.08)  # the peak at one held value, 0.02 s
    assert ax.N == pytest.approx(sigma / math.sqrt(slow), rel=0.10)
    c = ax.curve
    sure = (c.tau_s >= ax.fit_from_tau_s) & (c.edf > 20)
    assert np.all(np.abs(ax.model_adev(c.tau_s[sure]) / c.adev[sure] - 1) < 0.15)


def test_t265_rest(tmp_path: Path) -> None:
    """The T265's rest through the text logs' clock repair (0.01 s stamps of a 200 Hz clock).
    Its accelerometer is published at 200 Hz but sampled slower: the fit starts past the hump
    (measured 0.08 s); gyro N 1.29e-4 .. 1.71e-4 rad/s/sqrt(Hz), accel N 1.18e-3 .. 1.41e-3
    m/s^2/sqrt(Hz) on the 50 s rest from 8.2 s."""
    data = Path(__file__).parent / "data" / "t265-realsense"
    out = tmp_path / "t265.noise.json"
    code, text = _quiet(["noise", str(data / "t265_acc.txt.gz"), "--gyro",
                         str(data / "t265_gyro.txt.gz"), "--out", str(out), "--png",
                         str(tmp_path / "t265.png")])
    assert code == 0, text
    doc = json.loads(out.read_text())
    assert 45 < doc["span_s"][1] - doc["span_s"][0] < 55
    assert all(0.04 < t < 0.2 for t in doc["accel"]["fit_from_tau_s"])
    assert all(1.1e-4 < n < 1.9e-4 for n in doc["gyro"]["N"])
    assert all(1.0e-3 < n < 1.6e-3 for n in doc["accel"]["N"])
    assert any("rebuilt" in n for n in doc["notes"])


def test_without_the_noise_extra_the_message_says_what_to_install(monkeypatch) -> None:
    """allantools is the ``sysid[noise]`` extra: without it, a one-line ConfigError."""
    import sys

    from sysid.model.errors import ConfigError

    monkeypatch.setitem(sys.modules, "allantools", None)  # import allantools -> ImportError
    with pytest.raises(ConfigError, match=r"needs the noise extra: pip install 'sysid\[noise\]'"):
        allan_curve(np.random.default_rng(0).normal(size=4096), 100.0)


#: Seeded 10-minute rests at 50 Hz, 30 axes per model: white noise with a rate random walk, with
#: bias instability, with both (corners near the middle of the curve, so that each term is seen
#: but not by much). The 2-sigma intervals [lower, upper] should hold the truth on 95.4% of the
#: axes: at least 25 of 30 (the count falls below that with probability 0.006 at 95.4%).
#: Before the correlated fit, on 40-minute logs at 100 Hz of white noise plus a random walk,
#: the reported K_upper lay below the true K on 11 of 24 axes (0 after; B never resolved).
COVERAGE_MODELS = {"white+walk": (0.0, 1.5e-4), "white+instability": (2e-4, 0.0),
                   "all three": (2e-4, 1.5e-4)}


@pytest.mark.parametrize("model", list(COVERAGE_MODELS))
def test_the_bounds_hold_at_their_stated_level(model: str) -> None:
    rate, N = 50.0, 1e-3
    B, K = COVERAGE_MODELS[model]
    rng = np.random.default_rng([21, len(model)])
    n = int(600 * rate)
    inside = dict.fromkeys("NBK", 0)
    resolved = dict.fromkeys("NBK", 0)
    for _ in range(30):
        ax = fit_allan(allan_curve(simulate_noise(rng, n, rate, N, B, K), rate), n, rate)
        for term, truth in zip("NBK", (N, B, K), strict=True):
            assert 0 <= ax.lower(term) <= getattr(ax, term) <= ax.upper(term)
            inside[term] += ax.lower(term) <= truth <= ax.upper(term)
            resolved[term] += ax.resolved[term]
    assert min(inside.values()) >= 25, inside
    assert resolved["N"] == 30
    for term, truth in (("B", B), ("K", K)):
        if truth == 0:  # resolved means the lower bound is above 0: 2.3% one-sided
            assert resolved[term] <= 3, resolved
