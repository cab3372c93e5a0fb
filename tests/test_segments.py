import json

import numpy as np
import pytest
from conftest import ideal_simulator

from sysid.model.chunk import concat_chunks, rechunk
from sysid.stream.segments import NoiseEstimate, SegmentAccumulator, estimate_noise, segment_stats
from sysid.stream.simulate import SimConfig, Simulator, paper2018_config, paper2018_simulator


def _stats(chunks, fs=100.0):
    return [s.to_dict() for s in segment_stats(chunks, fs)]


def test_chunk_size_does_not_change_the_statistics():
    whole = paper2018_simulator(np.random.default_rng(1), plan="table2").run()
    ref = _stats([whole])
    for size in (1, 7, 1000):
        got = _stats(rechunk([whole], size) if size > 1 else (whole[i:i + 1]
                     for i in range(len(whole))))
        assert len(got) == len(ref)
        for a, b in zip(got, ref, strict=True):
            for k in a:
                np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-9, err_msg=k)


def test_state_round_trip_mid_stream():
    whole = paper2018_simulator(np.random.default_rng(2), plan="table2").run()
    acc = SegmentAccumulator(100.0)
    done = acc.update(whole[:12345])
    acc2 = SegmentAccumulator.from_state(json.loads(json.dumps(acc.get_state())))
    done += acc2.update(whole[12345:]) + acc2.finish()
    ref = segment_stats([whole], 100.0)
    assert [s.to_dict() for s in done] == [s.to_dict() for s in ref]


def test_moves_never_enter_a_segment():
    whole = paper2018_simulator(np.random.default_rng(3), plan="table2").run()
    segs = segment_stats([whole], 100.0)
    assert len(segs) == 6
    assert sum(s.n for s in segs) == int(np.sum(whole.mode != 2))
    assert all(s.segment >= 0 for s in segs)


def test_noise_estimate_without_quantisation_matches_the_density():
    ideal = ideal_simulator()
    cfg = SimConfig(**{**vars(ideal.config), "noise": paper2018_config().noise})
    sim = Simulator(ideal.plan, ideal.truth, ideal.turntable, cfg, np.random.default_rng(4))
    noise = estimate_noise(segment_stats(sim.chunks(), 100.0))
    stated = NoiseEstimate.from_densities(*sim.meta.stated_noise, sim.meta)
    np.testing.assert_allclose(noise.acc_var / stated.acc_var, 1.0, atol=0.35)
    np.testing.assert_allclose(noise.gyro_var / stated.gyro_var, 1.0, atol=0.25)


def _dwells(rss_per_block, dof=9, m=100, k=12):
    """k quantised dwell statistics whose block RSS is exactly ``dof`` times
    ``rss_per_block`` (3,) plus the quantisation's expected share, counts^2."""
    from sysid.stream.segments import QUANT_VAR, SegmentStats

    q = QUANT_VAR * (dof + 1)
    rss = dof * np.asarray(rss_per_block, float) + q
    return [SegmentStats(segment=i, mode=0, n=(dof + 1) * m, block_samples=m, block_dof=dof,
                         acc_rss=rss, gyro_rss=rss, quant_rss=q) for i in range(k)]


def test_a_triad_whose_axes_agree_takes_their_mean_and_says_its_dof():
    """Three axes of one white noise (m s^2 = 0.5 counts^2 per block; 12 dwells of 9 block
    dof each) share it, on more dof than one axis's 108 blocks (V = 1000 s^2 + 1/6 = 5.17
    counts^2: 184 by 2 V^2 / var(V)); an axis with 4x the noise keeps its own, as do the
    others, and the dof are the least determined axis's."""
    same = estimate_noise(_dwells([0.5, 0.5, 0.5]))
    np.testing.assert_allclose(same.acc_var, 0.005, rtol=1e-12)
    assert 150 < same.acc_dof <= 3 * 108
    apart = estimate_noise(_dwells([2.0, 0.5, 0.5]))
    np.testing.assert_allclose(apart.acc_var, [0.02, 0.005, 0.005], rtol=1e-12)
    assert 30 < apart.acc_dof <= 108


def test_block_samples_validation():
    with pytest.raises(ValueError, match="block_samples must be >= 2"):
        SegmentAccumulator(100.0, block_samples=1)
    assert len(concat_chunks([paper2018_simulator(np.random.default_rng(0),
                                                  plan="table2").run()])) > 0


def test_one_shared_pass_gives_every_method_the_streaming_result(paper_session):
    """``segment_pass`` once + ``run_on_segments`` per method == ``run_estimator`` per method
    (guard and segment statistics computed once instead of once per method; the systematic
    methods read the pass's guarded chunks)."""
    from sysid.estimators import METHODS, make_estimator
    from sysid.estimators.runner import run_estimator, run_on_segments, segment_pass
    from sysid.io.calibration import PARAMETER_NAMES

    sim, _ = paper_session
    chunks = list(sim.chunks())
    shared = segment_pass(sim.meta, chunks, keep_chunks=True)  # the systematic family's
    assert shared.samples == sum(len(c) for c in chunks)
    for method in METHODS:
        a = run_estimator(make_estimator(method, sim.meta), chunks, final=False).calibration
        b = run_on_segments(make_estimator(method, sim.meta), shared, final=False).calibration
        va, vb, sa, sb = a.values(), b.values(), a.sigmas(), b.sigmas()
        for n in PARAMETER_NAMES:
            assert vb[n] == pytest.approx(va[n], rel=1e-9, abs=1e-15, nan_ok=True), (method, n)
            assert sb[n] == pytest.approx(sa[n], rel=1e-9, abs=1e-15, nan_ok=True), (method, n)
        assert b.diagnostics["faults"] == a.diagnostics["faults"]


@pytest.mark.parametrize("jitter_s", [0.0, 1e-5, 1e-4])
def test_sample_time_jitter_is_estimated_from_the_pulses(jitter_s):
    """The slope of -lag1 on R^2 (estimate_jitter) recovers the simulator's jitter at 100 Hz
    (measured over eight sessions: 1-19% off at 1e-5 s, 0-2% at 1e-4 s) and reads 0 without
    one (the slope's t over every prefix of twelve jitter-free streams: at most 3.0, under
    JITTER_T = 4). At 20 Hz a 1e-5 s jitter reads t 3.1-3.9: not taken."""
    from sysid.stream.noise import NoiseSpec
    from sysid.stream.segments import estimate_jitter

    fs = 100.0
    noise = NoiseSpec.position_sigma(1e-5, 10.0, 0.01, 36.0, 9.8, sample_jitter_s=jitter_s)
    sim = paper2018_simulator(np.random.default_rng(4), sample_rate_hz=fs, noise=noise)
    got = np.sqrt(estimate_jitter(segment_stats(sim.chunks(), fs)))
    if jitter_s:
        assert got == pytest.approx(jitter_s, rel=0.3 if jitter_s < 1e-4 else 0.06)
    else:
        assert got == 0.0


def test_jitter_adds_endpoint_variance_along_the_rate():
    """2 |R|^2 var(e) on every axis of a sum (R: the mean rate vector, counts/s)."""
    from sysid.stream.segments import SegmentStats

    seg = SegmentStats(0, 1, n=100, duration_s=2.0, acc_sum=np.array([30.0, 40.0, 0.0]),
                       gyro_sum=np.zeros(3))
    nm = NoiseEstimate(np.full(3, 0.5), np.zeros(3), 10, 10, jitter_var_s2=1e-4)
    np.testing.assert_allclose(nm.sum_variance(seg, "acc"),
                               100 * 0.5 + 1 / 6 + 2 * 1e-4 * 25.0**2)
    np.testing.assert_allclose(nm.sum_variance(seg, "gyro"), 1 / 6)
