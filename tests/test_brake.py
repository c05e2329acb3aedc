"""The one emergency brake (core.brake) of CoPlanner and PDM-Closed: hand-computed profiles and geometry."""

import numpy as np
import pytest

from core.brake import BRAKE_PATH_HEADING, brake_poses, constant_speed_distances, stop_distances
from core.datatypes import DT, STATE_DIM, StateIndex
from core.pdm_closed import emergency_brake_speed
from core.route import Path


def _state(v=0.0, a=0.0, heading=0.0, x=0.0, y=0.0):
    s = np.zeros(STATE_DIM)
    s[[StateIndex.X, StateIndex.Y, StateIndex.HEADING, StateIndex.VX, StateIndex.AX]] = [x, y, heading, v, a]
    return s


def test_stop_decelerates_at_the_given_rate_and_holds_at_v_0():
    # 8 m/s at 4 m/s^2: v = 8 - 4 t, stops at t = 2 s (frame 20) after 8^2 / (2 * 4) = 8 m
    s = stop_distances(8.0, 4.0)
    assert s.shape == (81,) and s[0] == 0.0
    assert s[5] == pytest.approx(8 * 0.5 - 2 * 0.5**2)  # 3.5 m at 0.5 s
    assert s[10] == pytest.approx(6.0)  # 8 - 2 at 1 s
    assert s[20] == pytest.approx(8.0) and (s[20:] == s[20]).all()  # stopped, then held
    v = np.diff(s) / DT  # mean speed over each step: 8 - 4 (k + 1/2) DT
    np.testing.assert_allclose(v[:20], 8.0 - 4.0 * (np.arange(20) + 0.5) * DT)
    np.testing.assert_allclose(v[20:], 0.0, atol=1e-12)
    np.testing.assert_array_equal(stop_distances(-3.0, 4.0), 0.0)  # reversing counts as standing
    assert stop_distances(8.0, 4.0, horizon=10).shape == (11,)


def test_straight_brake_holds_the_heading():
    h = np.pi / 2
    poses = brake_poses(_state(v=8.0, heading=h, x=1.0, y=2.0), stop_distances(8.0, 4.0))
    assert poses.shape == (81, 3)
    np.testing.assert_allclose(poses[:, 0], 1.0, atol=1e-12)
    np.testing.assert_allclose(poses[:, 1], 2.0 + stop_distances(8.0, 4.0))
    assert poses[-1, 1] == pytest.approx(2.0 + 8.0)  # 8 m stopping distance
    assert (poses[:, 2] == h).all()


@pytest.mark.parametrize(
    "v,a,speed",
    [
        (4.0, 0.0, 1.1 * (4.0 - 4.05)),  # above 0.2 m/s: 1.1 (v + clip(-10 v, -4.05, 2.4)) = -0.055 m/s
        (0.1, -1.0, 0.6),  # at most 0.2 m/s: clip(-4 v - a) = -0.4 + 1
        (0.1, 5.0, -4.05),  # clipped at the comfort bound
    ],
)
def test_pdm_brake_holds_its_one_step_speed(v, a, speed):
    state = _state(v=v, a=a, heading=0.3)
    assert emergency_brake_speed(state) == pytest.approx(speed)
    poses = brake_poses(state, constant_speed_distances(emergency_brake_speed(state)))
    t = np.arange(81) * DT
    np.testing.assert_allclose(poses[:, 0], speed * t * np.cos(0.3))
    np.testing.assert_allclose(poses[:, 1], speed * t * np.sin(0.3))
    assert (poses[:, 2] == 0.3).all()


def test_stop_follows_a_curved_path():
    radius = 40.0
    phi = np.linspace(0.0, np.pi / 2, 400)
    path = Path.from_polyline(np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi))], -1), 0.5)
    state = _state(v=12.0, y=0.5)  # 0.5 m left of the arc's start, heading along it
    poses = brake_poses(state, stop_distances(12.0, 4.0), path=path)
    assert poses.shape == (81, 3)
    np.testing.assert_allclose(poses[0], state[:3])
    # every pose stays on the arc at the ego's offset (inside the bend: radius - 0.5)
    r = np.hypot(poses[:, 0], poses[:, 1] - radius)
    np.testing.assert_allclose(r, radius - 0.5, atol=0.02)
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T) / DT
    assert (np.diff(step) <= 1e-6).all() and step[-1] < 1e-9  # monotone deceleration to a stop
    assert step[0] == pytest.approx((12.0 - 0.5 * 4.0 * DT) * (radius - 0.5) / radius, abs=0.05)  # inner side
    stop = 12.0**2 / (2 * 4.0)  # 18 m along the arc, at radius 39.5 -> heading change 18 / 40 rad
    assert poses[-1, 2] == pytest.approx(stop / radius, abs=0.01)
    # off the path's heading (a U-turn) or far from it: a straight stop along the heading
    state[StateIndex.HEADING] = BRAKE_PATH_HEADING + 0.1
    straight = brake_poses(state, stop_distances(12.0, 4.0), path=path)
    np.testing.assert_allclose(straight[:, 2], state[StateIndex.HEADING])
    state[StateIndex.HEADING], state[StateIndex.Y] = 0.0, 5.0
    np.testing.assert_allclose(brake_poses(state, stop_distances(12.0, 4.0), path=path)[:, 1], 5.0)
    # an arc shorter (8 m) than the stop (18 m): straight
    short = Path.from_polyline(np.stack([radius * np.sin(phi / 7.85), radius * (1 - np.cos(phi / 7.85))], -1), 0.5)
    state[StateIndex.Y] = 0.5
    assert short.length < stop
    np.testing.assert_allclose(brake_poses(state, stop_distances(12.0, 4.0), path=short)[:, 1], 0.5)
