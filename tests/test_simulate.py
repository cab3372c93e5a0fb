import json
import re
from dataclasses import asdict

import numpy as np
import pytest
from conftest import ideal_simulator

from sysid.model.chunk import MOVE, RATE, STATIC, concat_chunks
from sysid.model.errors import ConfigError
from sysid.model.turntable import ideal_up_k
from sysid.model.units import DEG
from sysid.stream.noise import NoiseSource, NoiseSpec
from sysid.stream.segments import NoiseEstimate, segment_stats
from sysid.stream.simulate import SimConfig, Simulator, paper2018_config, paper2018_simulator


def test_stream_equals_whole_and_is_seeded():
    sim = paper2018_simulator(np.random.default_rng(5), plan="table2")
    whole = sim.run()
    parts = concat_chunks(paper2018_simulator(np.random.default_rng(5), plan="table2").chunks(7))
    for name in ("t_s", "segment", "mode", "outer_deg", "acc", "gyro"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    other = paper2018_simulator(np.random.default_rng(6), plan="table2").run()
    assert not np.array_equal(other.acc, whole.acc)


def test_labels_and_whole_revolutions():
    ch = paper2018_simulator(np.random.default_rng(0), plan="table2").run()
    assert np.all(ch.segment[ch.mode == MOVE] == -1)
    assert np.all(np.diff(ch.t_s) > 0)
    for seg in np.unique(ch.segment[ch.mode == RATE]):
        m = ch.segment == seg
        span = ch.outer_deg[m][-1] - ch.outer_deg[m][0] + 0.1  # one sample of 0.1 deg
        assert abs(span - 360.0) < 1e-9


def test_quantised_pulses_sum_to_the_integral_within_one_pulse():
    a = paper2018_simulator(np.random.default_rng(2), plan="table2").run()
    sim = paper2018_simulator(np.random.default_rng(2), plan="table2")
    b = Simulator(sim.plan, sim.truth, sim.turntable, SimConfig(**{**vars(sim.config),
                  "quantise": False}), np.random.default_rng(2)).run()
    assert np.all(a.acc == np.round(a.acc)) and not np.all(b.acc == np.round(b.acc))
    for q, u in ((a.acc, b.acc), (a.gyro, b.gyro)):
        assert np.max(np.abs(np.cumsum(q, axis=0) - np.cumsum(u, axis=0))) <= 1.0


def test_position_means_match_the_model_within_the_stated_noise():
    """Noisy, quantised session on an error-free turntable: every dwell's mean output deviates
    from the model by the stated noise (chi-square over 16 dwells x 3 axes)."""
    ideal = ideal_simulator()
    cfg = SimConfig(**{**vars(ideal.config), "noise": paper2018_config().noise, "quantise": True})
    sim = Simulator(ideal.plan, ideal.truth, ideal.turntable, cfg, np.random.default_rng(11))
    meta = sim.meta
    noise = NoiseEstimate.from_densities(*meta.stated_noise, meta)
    z = []
    for s in segment_stats(sim.chunks(), meta.sample_rate_hz):
        if s.mode != STATIC:
            continue
        up = ideal_up_k(s.middle_deg * DEG, s.inner_deg * DEG, s.outer_deg * DEG)
        model = sim.truth.accel.apply(sim.truth.C_b_k @ up * meta.gravity_mps2)
        z.append((s.acc_mean_mps2(meta) - model) / np.sqrt(noise.acc_mean_var(s, meta)))
    z = np.concatenate(z)
    assert len(z) == 48
    assert 0.6 < np.mean(z**2) < 1.5 and np.max(np.abs(z)) < 4.0


def test_static_means_match_the_commanded_chain_on_an_ideal_table(ideal_session):
    sim, segs = ideal_session
    for s in segs:
        if s.mode != STATIC:
            continue
        up = ideal_up_k(s.middle_deg * DEG, s.inner_deg * DEG, s.outer_deg * DEG)
        f_b = sim.truth.C_b_k @ up * sim.meta.gravity_mps2
        np.testing.assert_allclose(s.acc_mean_mps2(sim.meta), sim.truth.accel.apply(f_b),
                                   rtol=0, atol=1e-12)


# -- the noise models (sysid.stream.noise) -------------------------------------------------

ALL_MODELS = NoiseSpec(accel_density=2e-4, gyro_density=3e-7,
                       accel_bias_instability_mps2=2e-5, gyro_bias_instability_radps=5e-8,
                       accel_bias_rw_mps2_per_sqrt_s=1e-6, gyro_bias_rw_radps_per_sqrt_s=1e-9,
                       temperature_rate_K_per_h=5.0, accel_temp_coeff_mps2_per_K=(1e-5, -2e-5, 0),
                       gyro_temp_coeff_radps_per_K=1e-8, sample_jitter_s=1e-4, student_t_dof=5.0)


def _adev(y: np.ndarray, m: int) -> np.ndarray:
    """Overlapping Allan deviation of rate samples y (n, k) at dt = 1 over m samples."""
    th = np.concatenate([np.zeros((1, y.shape[1])), np.cumsum(y, axis=0)])
    d = th[2 * m:] - 2 * th[m:-m] + th[:-2 * m]
    return np.sqrt(np.mean(d**2, axis=0) / (2 * m**2))


def _increments(seed: int, n: int = 200_000, **spec) -> np.ndarray:
    src = NoiseSource(NoiseSpec(**spec), 1.0, np.random.default_rng(seed))
    return src.gyro.increments(np.arange(n + 1.0), 1.0)


def test_every_noise_model_streams_independently_of_the_chunk_size_and_is_seeded():
    def sim(seed):
        return paper2018_simulator(np.random.default_rng(seed), plan="table2", noise=ALL_MODELS)

    whole = sim(4).run()
    parts = concat_chunks(sim(4).chunks(333))
    for name in ("t_s", "acc", "gyro", "outer_deg"):
        np.testing.assert_array_equal(getattr(parts, name), getattr(whole, name))
    plain = paper2018_simulator(np.random.default_rng(4), plan="table2").run()
    np.testing.assert_array_equal(whole.t_s, plain.t_s)  # jitter: the stamps stay nominal
    assert not np.array_equal(sim(5).run().gyro, whole.gyro)


def test_the_sidecar_states_what_was_simulated(tmp_path):
    from sysid.io.session import read_meta, write_session

    sim = paper2018_simulator(np.random.default_rng(0), plan="table2", noise=ALL_MODELS)
    write_session(tmp_path / "s.csv", sim.meta, sim.chunks())
    stated = read_meta(tmp_path / "s.csv").extra["simulator"]["noise"]
    assert stated == json.loads(json.dumps(asdict(ALL_MODELS)))
    assert stated["gyro_bias_rw_radps_per_sqrt_s"] == 1e-9


def test_bias_instability_gives_the_flicker_floor_of_the_allan_deviation():
    """IEEE Std 952: flicker of coefficient B has an Allan floor of 0.664 B; measured 0.65 at
    30 s over 2e5 s, three axes."""
    B = 1e-3
    floor = _adev(_increments(1, gyro_bias_instability_radps=B), 30) / B
    assert np.all((floor > 0.60) & (floor < 0.70)), floor


def test_rate_random_walk_and_white_noise_give_their_allan_slopes():
    K, N = 1e-3, 2e-2
    rrw = _adev(_increments(2, gyro_bias_rw_radps_per_sqrt_s=K), 100) / (K * np.sqrt(100 / 3))
    assert np.all((rrw > 0.85) & (rrw < 1.15)), rrw
    white = _adev(_increments(3, gyro_density=N), 100) / (N / np.sqrt(100))
    assert np.all((white > 0.95) & (white < 1.05)), white


def test_student_t_noise_keeps_the_rms_and_has_heavy_tails():
    N = 1.0
    y = _increments(4, 300_000, gyro_density=N, student_t_dof=8.0)
    assert np.all(np.abs(y.std(axis=0) / N - 1.0) < 0.02)
    excess = np.mean(y**4, axis=0) / np.mean(y**2, axis=0) ** 2 - 3.0  # 6 / (dof - 4) = 1.5
    assert np.all((excess > 1.0) & (excess < 2.2)), excess
    gauss = _increments(4, 300_000, gyro_density=N)
    assert np.all(np.abs(np.mean(gauss**4, axis=0) / np.mean(gauss**2, axis=0) ** 2 - 3) < 0.1)


def test_temperature_drift_moves_the_bias_by_the_stated_coefficient():
    y = _increments(0, 3600, temperature_rate_K_per_h=2.0, gyro_temp_coeff_radps_per_K=1e-6)
    # white draws at zero density are zero: only the ramp, 2 K/h * 1e-6 /K over each second
    np.testing.assert_allclose(y[:, 0], 2e-6 / 3600 * (np.arange(3600) + 0.5), rtol=1e-12)
    assert np.all(y[:, 0] == y[:, 2])


def test_jitter_moves_the_boundaries_continuously_and_keeps_the_stamps():
    src = NoiseSource(NoiseSpec(sample_jitter_s=1e-4), 0.01, np.random.default_rng(0))
    nominal = 0.01 * np.arange(100_001)
    a, b = src.boundaries(nominal[:50_001]), src.boundaries(nominal[50_000:])
    assert a[-1] == b[0] and a[0] == 0.0
    off = np.concatenate([a, b[1:]]) - nominal
    assert 0.97e-4 < off[1:].std() < 1.03e-4 and np.max(np.abs(off)) <= 3e-4 * (1 + 1e-9)


@pytest.mark.parametrize("spec, what", [
    ({"gyro_density": -1.0}, "gyro_density must be finite and >= 0"),
    ({"student_t_dof": 2.0}, "student_t_dof must be > 2"),
    ({"bias_instability_band_s": (10.0, 1.0)}, "0 < shortest < longest"),
    ({"gyro_temp_coeff_radps_per_K": (1.0, 2.0)}, "one value or three"),
])
def test_bad_noise_settings_are_refused(spec, what):
    with pytest.raises(ConfigError, match=what):
        NoiseSpec(**spec)


def test_jitter_beyond_a_sixth_of_the_interval_is_refused():
    with pytest.raises(ConfigError, match="sample_jitter_s 0.002 s must be below"):
        paper2018_simulator(np.random.default_rng(0), plan="table2",
                            noise=NoiseSpec(sample_jitter_s=2e-3)).run()


def test_simulate_cli_takes_the_noise_flags(tmp_path, capsys):
    from sysid.cli.app import main
    from sysid.io.session import read_meta
    from sysid.model.units import DEG_PER_H

    out = tmp_path / "n.csv"
    assert main(["simulate", "--plan", "table2", "--out", str(out),
                 "--gyro-bias-rw-dph-per-sqrt-s", "1.6e-4", "--student-t-dof", "6",
                 "--accel-bias-instability-g", "1e-6"]) == 0
    stated = read_meta(out).extra["simulator"]["noise"]
    assert stated["gyro_bias_rw_radps_per_sqrt_s"] == pytest.approx(1.6e-4 * DEG_PER_H)
    assert stated["student_t_dof"] == 6.0 and stated["accel_bias_instability_mps2"] > 0


@pytest.mark.parametrize(("setting", "message"), [
    ({"sample_rate_hz": 0.0}, "sample_rate_hz must be in (0, 100000] Hz, got 0"),
    ({"sample_rate_hz": float("nan")}, "sample_rate_hz must be in (0, 100000] Hz, got nan"),
    ({"latitude_deg": 91.0}, "latitude_deg must be in [-90, 90] deg, got 91"),
    ({"slew_accel_dps2": -1.0}, "slew_accel_dps2 must be in (0, inf] deg/s^2, got -1"),
    ({"settle_s": -0.1}, "settle_s must be >= 0 s, got -0.1"),
    ({"gravity_mps2": 0.0}, "gravity_mps2 must be in (0, 100) m/s^2, got 0")])
def test_simulator_settings_are_checked(setting, message):
    """A setting out of range is a ConfigError naming it (a zero sample rate was a
    ZeroDivisionError from ``sysid simulate``)."""
    from sysid.model.errors import ConfigError
    from sysid.stream.simulate import SimConfig

    with pytest.raises(ConfigError, match=re.escape(f"simulator: {message}")):
        SimConfig(**setting)
