"""ClockAligner: offset and drift of a node clock from arrival times, robust to jitter and delays."""

from __future__ import annotations

import numpy as np
import pytest

from server.live.clock import ClockAligner

SERVER0 = 1_765_000_000.0  # a time.time() of today's order: float64 precision matters


def simulate(duration_s, *, rate_hz=100.0, drift_ppm=100.0, node0_us=123_456_789, min_delay_s=0.0003,
             jitter_mean_s=0.002, outlier_fraction=0.0, outlier_s=(0.02, 0.3), seed=0):
    """Sampling instants (server s), node stamps (µs) and arrival times (server s)."""
    rng = np.random.default_rng(seed)
    true_s = SERVER0 + np.arange(0, duration_s, 1.0 / rate_hz)
    node_us = np.round(node0_us + (true_s - SERVER0) * (1 + drift_ppm * 1e-6) * 1e6).astype(np.int64)
    delay = min_delay_s + rng.exponential(jitter_mean_s, len(true_s))
    late = rng.random(len(true_s)) < outlier_fraction
    delay[late] += rng.uniform(*outlier_s, late.sum())
    return true_s, node_us, true_s + delay


def run(true_s, node_us, arrival_s, aligner=None):
    aligner = aligner or ClockAligner()
    for n, a in zip(node_us.tolist(), arrival_s.tolist()):
        aligner.observe(n, a)
    return aligner


def error_ms(aligner, true_s, node_us):
    return np.abs(aligner.to_server(node_us) - true_s) * 1e3


def test_maps_node_time_within_2_ms_after_three_seconds_with_drift_and_jitter():
    true_s, node_us, arrival = simulate(3.0)
    aligner = run(true_s, node_us, arrival)
    assert error_ms(aligner, true_s[-100:], node_us[-100:]).max() < 2.0


def test_error_stays_below_2_ms_at_every_moment_after_warm_up():
    true_s, node_us, arrival = simulate(20.0, jitter_mean_s=0.003, outlier_fraction=0.02, seed=3)
    aligner = ClockAligner()
    worst = 0.0
    for i, (n, a) in enumerate(zip(node_us.tolist(), arrival.tolist())):
        aligner.observe(n, a)
        if i >= 100 and i % 10 == 0:  # after 1 s, as a runtime would use it: right after observing
            worst = max(worst, abs(aligner.to_server(n) - true_s[i]) * 1e3)
    assert worst < 2.0


def test_uses_earliest_arrivals_not_the_mean_delay():
    true_s, node_us, arrival = simulate(10.0, jitter_mean_s=0.005, seed=1)
    aligner = run(true_s, node_us, arrival)
    naive_ms = np.mean(arrival - true_s) * 1e3  # what averaging arrivals would be off by
    assert error_ms(aligner, true_s, node_us).mean() < 0.5 < naive_ms / 5


def test_estimates_100_ppm_drift_within_5_ppm():
    true_s, node_us, arrival = simulate(20.0, drift_ppm=100.0, seed=2)
    aligner = run(true_s, node_us, arrival)
    expected = (1 / (1 + 100e-6) - 1) * 1e6  # node fast by 100 ppm: server s per node s < 1
    assert aligner.drift_ppm == pytest.approx(expected, abs=5.0)


def test_occasional_long_delays_do_not_move_the_estimate():
    true_s, node_us, arrival = simulate(15.0, outlier_fraction=0.05, outlier_s=(0.05, 0.5), seed=4)
    aligner = run(true_s, node_us, arrival)
    assert error_ms(aligner, true_s[-500:], node_us[-500:]).max() < 2.0


def test_a_whole_second_of_delayed_arrivals_does_not_move_the_estimate():
    true_s, node_us, arrival = simulate(20.0, seed=5)
    stall = (true_s > SERVER0 + 10) & (true_s < SERVER0 + 11)
    arrival[stall] += 0.15  # a network stall: everything in that second is late
    aligner = run(true_s, node_us, arrival)
    assert error_ms(aligner, true_s[-200:], node_us[-200:]).max() < 2.0


def test_extrapolates_a_little_ahead_of_the_newest_observation():
    true_s, node_us, arrival = simulate(12.0, seed=6)
    aligner = run(true_s[:1000], node_us[:1000], arrival[:1000])
    assert error_ms(aligner, true_s[1000:1100], node_us[1000:1100]).max() < 2.0


def test_sparse_batches_at_10_hz_still_align():
    true_s, node_us, arrival = simulate(10.0, rate_hz=10.0, seed=7)
    aligner = run(true_s, node_us, arrival)
    assert error_ms(aligner, true_s[-20:], node_us[-20:]).max() < 2.0


def test_offset_is_server_minus_node_time_at_the_newest_observation():
    true_s, node_us, arrival = simulate(5.0, seed=8)
    aligner = run(true_s, node_us, arrival)
    assert aligner.offset_s == pytest.approx(true_s[-1] - node_us[-1] * 1e-6, abs=2e-3)


def test_a_node_clock_restart_starts_over_and_reconverges():
    true_s, node_us, arrival = simulate(6.0, node0_us=900_000_000, seed=9)
    aligner = run(true_s, node_us, arrival)
    t2, n2, a2 = simulate(4.0, node0_us=5_000, seed=10)
    t2 += 6.0
    a2 += 6.0
    run(t2, n2, a2, aligner)
    assert aligner.resets == 1
    assert error_ms(aligner, t2[-50:], n2[-50:]).max() < 2.0


def test_to_server_accepts_arrays_and_refuses_before_any_observation():
    aligner = ClockAligner()
    assert not aligner.ready
    with pytest.raises(RuntimeError):
        aligner.to_server(0)
    aligner.observe(1_000_000, SERVER0)
    out = aligner.to_server(np.array([1_000_000, 2_000_000]))
    assert out.shape == (2,) and out[1] - out[0] == pytest.approx(1.0)
    assert aligner.to_server(1_000_000) == pytest.approx(SERVER0)


def test_non_finite_arrival_times_are_ignored():
    aligner = ClockAligner()
    aligner.observe(0, float("nan"))
    assert not aligner.ready


def test_status_reads_from_another_thread_while_observing_never_fail():
    import threading

    true_s, node_us, arrival = simulate(30.0, seed=11)
    aligner = ClockAligner(window_s=5.0)
    done = threading.Event()
    errors = []

    def reader():
        while not done.is_set():
            try:
                _ = aligner.offset_s, aligner.drift_ppm
            except Exception as err:  # noqa: BLE001 — the test is that nothing is raised
                errors.append(err)

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        run(true_s, node_us, arrival, aligner)
    finally:
        done.set()
        thread.join()
    assert not errors


def test_a_backlog_sent_in_one_burst_at_start_is_not_taken_for_drift():
    """A node started before its server sends what it buffered at once when it connects: 3 s of
    samples arriving within 30 ms, then live.  That is not a clock running 100 % fast: the
    mapping of the live samples is right within 2 ms once the window holds live buckets."""
    true_s, node_us, arrival = simulate(40.0, drift_ppm=50.0, seed=4)
    backlog = true_s < SERVER0 + 3.0
    arrival = arrival.copy()
    arrival[backlog] = SERVER0 + 3.0 + np.linspace(0.0, 0.03, backlog.sum())
    aligner = ClockAligner()
    worst = []
    for k, (n, a) in enumerate(zip(node_us.tolist(), arrival.tolist())):
        aligner.observe(n, a)
        if true_s[k] > SERVER0 + 8.0 and k % 50 == 0:
            worst.append(float(error_ms(aligner, true_s[k:k + 1], node_us[k:k + 1])[0]))
    assert max(worst) < 2.0, max(worst)
    assert abs(aligner.drift_ppm + 50.0) < 20.0, aligner.drift_ppm  # a node clock 50 ppm fast
