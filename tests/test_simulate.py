import numpy as np
from conftest import ideal_simulator

from sysid.model.chunk import MOVE, RATE, STATIC, concat_chunks
from sysid.model.turntable import ideal_up_k
from sysid.model.units import DEG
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
