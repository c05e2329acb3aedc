"""LQR tracker and kinematic bicycle: hand-computed steps and convergence on references."""

import numpy as np
import pytest

from core import bicycle, lqr
from core.datatypes import STATE_DIM, StateIndex
from core.tracking import simulate_plans, simulate_plans_reference


def _state(x=0.0, y=0.0, heading=0.0, v=0.0, accel=0.0, steering=0.0):
    s = np.zeros(STATE_DIM)
    s[[StateIndex.X, StateIndex.Y, StateIndex.HEADING, StateIndex.VX, StateIndex.AX, StateIndex.STEERING]] = [
        x,
        y,
        heading,
        v,
        accel,
        steering,
    ]
    return s


def test_bicycle_step_matches_hand_computation():
    s = _state(v=10.0, steering=0.1)
    out = bicycle.propagate(s[None], np.array([3.0]), np.array([0.3]))[0]
    # accel lag gain dt/(dt+0.2) = 1/3, steering lag gain dt/(dt+0.05) = 2/3
    assert out[StateIndex.AX] == pytest.approx(1.0)
    assert out[StateIndex.X] == pytest.approx(1.0)  # old speed, old heading
    assert out[StateIndex.Y] == pytest.approx(0.0)
    assert out[StateIndex.HEADING] == pytest.approx(0.1 * 10.0 * np.tan(0.1) / 3.089)
    assert out[StateIndex.VX] == pytest.approx(10.1)
    steer_rate = (2 / 3) * 0.1 * 0.3 / 0.1
    assert out[StateIndex.STEERING_RATE] == pytest.approx(steer_rate)
    assert out[StateIndex.STEERING] == pytest.approx(0.1 + 0.1 * steer_rate)
    assert out[StateIndex.YAW_RATE] == pytest.approx(10.1 * np.tan(out[StateIndex.STEERING]) / 3.089)


def test_bicycle_integrates_a_circle():
    # constant speed and steering -> a circle of radius L / tan(delta)
    delta = 0.1
    s = _state(v=5.0, steering=delta)
    xy = []
    for _ in range(2000):
        s = bicycle.propagate(s[None], np.array([0.0]), np.array([0.0]))[0]
        xy.append(s[:2])
    xy = np.array(xy)
    radius = 3.089 / np.tan(delta)
    center = np.array([0.0, radius])
    r = np.linalg.norm(xy - center, axis=1)
    assert np.abs(r - radius).max() < 0.05 * radius  # explicit Euler drifts outwards slowly


def test_bicycle_clips_steering():
    s = _state(v=1.0, steering=1.0)
    out = bicycle.propagate(s[None], np.array([0.0]), np.array([10.0]))[0]
    assert out[StateIndex.STEERING] == pytest.approx(np.pi / 3)


def test_longitudinal_gain_is_ten_elevenths():
    t = np.arange(81) * 0.1
    plan = np.stack([10.0 * t, 0 * t, 0 * t], -1)[None]
    ref = lqr.fit_profiles(plan)
    assert np.allclose(ref.velocity, 10.0, atol=1e-3)
    assert np.allclose(ref.curvature, 0.0, atol=1e-6)
    accel, steer = lqr.commands(_state(v=8.0)[None], ref, 0)
    assert accel[0] == pytest.approx(10.0 / 11.0 * 2.0, rel=1e-3)
    assert steer[0] == pytest.approx(0.0, abs=1e-9)


def test_stopping_controller():
    plan = np.zeros((1, 81, 3))
    ref = lqr.fit_profiles(plan)
    accel, steer = lqr.commands(_state(v=0.1)[None], ref, 0)
    assert accel[0] == pytest.approx(-0.5 * 0.1, abs=1e-6)
    assert steer[0] == 0.0


def test_lqr_converges_on_straight_reference():
    t = np.arange(151) * 0.1
    plan = np.stack([10.0 * t, 0 * t, 0 * t], -1)[None]
    states = simulate_plans(_state(y=0.5, v=10.0), plan)
    assert abs(states[0, -1, StateIndex.Y]) < 0.05
    assert abs(states[0, -1, StateIndex.VX] - 10.0) < 0.05
    assert abs(states[0, -1, StateIndex.HEADING]) < 0.01


def test_lqr_converges_on_curved_reference():
    radius, v = 50.0, 10.0
    t = np.arange(151) * 0.1
    ang = v * t / radius
    plan = np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang], -1)[None]
    states = simulate_plans(_state(v=v), plan)
    r = np.hypot(states[0, :, 0], states[0, :, 1] - radius)
    assert np.abs(r[-50:] - radius).max() < 0.3  # settled on the circle
    assert np.abs(states[0, -1, :2] - plan[0, -1, :2]).max() < 1.0


def test_simulate_plans_rejects_nan():
    plan = np.zeros((1, 10, 3))
    plan[0, 3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        simulate_plans(_state(), plan)


def test_closed_form_lateral_model_matches_step_composition():
    rng = np.random.default_rng(0)
    b, n, dt, wheelbase = 5, 10, 0.1, 3.089
    v0, accel, kappa = rng.uniform(0, 15, b), rng.uniform(-3, 2, b), rng.uniform(-0.05, 0.05, (b, n))
    big_a = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
    big_b, g = np.zeros((b, 3)), np.zeros((b, 3))
    for k in range(n):  # the textbook composition of nuPlan's per-step matrices
        vk = v0 + k * dt * accel
        ak = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
        ak[:, 0, 1] = vk * dt
        ak[:, 1, 2] = vk * dt / wheelbase
        big_a = ak @ big_a
        big_b = np.einsum("bij,bj->bi", ak, big_b)
        big_b[:, 2] += dt
        g = np.einsum("bij,bj->bi", ak, g)
        g[:, 1] -= vk * kappa[:, k] * dt
    a2, b2, g2 = lqr.lateral_model(v0, accel, kappa)
    assert np.allclose(a2, big_a) and np.allclose(b2, big_b) and np.allclose(g2, g)


def test_moment_form_matches_the_explicit_lateral_model():
    rng = np.random.default_rng(3)
    t = np.arange(61) * 0.1
    plans = np.stack([8 * t, 2 * np.sin(0.3 * t), np.arctan2(0.6 * np.cos(0.3 * t), 8)], -1)[None].repeat(4, 0)
    plans[1:, :, 1] *= rng.uniform(0.5, 2.0, (3, 1))
    ref = lqr.fit_profiles(plans)
    v0, accel = rng.uniform(0, 12, 4), rng.uniform(-3, 2, 4)
    for i in (0, 7, 55, 60):
        kappa = ref.curvature[:, np.minimum(i + np.arange(10), 60)]
        expected = lqr.lateral_model(v0, accel, kappa)
        got = lqr._lateral_from_moments(v0, accel, ref.moments[:, i], 10, lqr.LQRConfig())
        for e, g in zip(expected, got):
            np.testing.assert_allclose(g, e, rtol=1e-9, atol=1e-12)


def test_compiled_tracker_equals_the_numpy_reference():
    # random curvy references from random states, including a stop (the stopping controller) and
    # headings around +-pi (angle wrapping): the kernel must reproduce lqr.commands + bicycle.propagate
    rng = np.random.default_rng(3)
    t = np.arange(81) * 0.1
    v = np.r_[rng.uniform(0.0, 18.0, 11), 0.0][:, None]
    h0 = np.r_[rng.uniform(-np.pi, np.pi, 11), np.pi - 0.01][:, None]
    k = rng.uniform(-0.08, 0.08, (12, 1))
    h = h0 + k * v * t
    plans = np.stack([np.cumsum(v * np.cos(h) * 0.1, 1), np.cumsum(v * np.sin(h) * 0.1, 1), h], -1)
    starts = np.stack([_state(y=rng.uniform(-1, 1), heading=float(h0[i, 0]) + rng.uniform(-0.2, 0.2),
                              v=rng.uniform(0, 15), accel=rng.uniform(-2, 2), steering=rng.uniform(-0.1, 0.1))
                       for i in range(12)])  # fmt: skip
    starts[-1, StateIndex.VX] = 0.1  # standing still on a standing reference
    fast, ref = simulate_plans(starts, plans), simulate_plans_reference(starts, plans)
    assert fast.shape == ref.shape == (12, 81, STATE_DIM)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-9)
    short = simulate_plans(starts, plans, steps=30)
    np.testing.assert_allclose(short, ref[:, :31], rtol=0, atol=1e-9)
