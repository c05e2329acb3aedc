"""Build planner observations: from a logged scene (training data, log replay) or a sim history."""

from __future__ import annotations

import numpy as np

from .datatypes import DT, HISTORY_FRAMES, STATE_DIM, AgentsHistory, Observation, Scene, StateIndex
from .geometry import center_to_rear_axle, wrap_angle


def ego_states_from_log(scene: Scene) -> np.ndarray:
    """Rear-axle ego states (F, STATE_DIM) derived from the logged centre track.

    Velocity is the body-frame velocity of the rear axle (lateral ~0), accelerations and yaw
    derivatives are finite differences; steering is recovered from the yaw rate.
    """
    tr = scene.ego.track
    spec = scene.ego_spec
    xy = center_to_rear_axle(tr.xy, tr.heading, spec.rear_axle_to_center)
    states = np.zeros((tr.num_frames, STATE_DIM))
    states[:, StateIndex.X] = xy[:, 0]
    states[:, StateIndex.Y] = xy[:, 1]
    states[:, StateIndex.HEADING] = tr.heading
    c, s = np.cos(tr.heading), np.sin(tr.heading)
    vlon = c * tr.velocity[:, 0] + s * tr.velocity[:, 1]
    states[:, StateIndex.VX] = vlon
    if tr.num_frames > 1:
        yaw_rate = np.gradient(np.unwrap(tr.heading), DT)
        states[:, StateIndex.AX] = np.gradient(vlon, DT)
        states[:, StateIndex.YAW_RATE] = yaw_rate
        states[:, StateIndex.YAW_ACCEL] = np.gradient(yaw_rate, DT)
        steer = np.arctan(spec.wheelbase * yaw_rate / np.maximum(np.abs(vlon), 0.5))
        states[:, StateIndex.STEERING] = np.clip(steer, -np.pi / 3, np.pi / 3)
        states[:, StateIndex.STEERING_RATE] = np.gradient(states[:, StateIndex.STEERING], DT)
    return states


def agents_history_from_log(scene: Scene, frame: int, history: int = HISTORY_FRAMES) -> AgentsHistory:
    """Logged agents over frames [frame - history + 1, frame]; agents invalid now are dropped."""
    lo = frame - history + 1
    idx = np.clip(np.arange(lo, frame + 1), 0, scene.num_frames - 1)
    keep = [a for a in scene.agents if a.track.valid[frame]]
    n = len(keep)
    xy = np.zeros((history, n, 2))
    heading = np.zeros((history, n))
    vel = np.zeros((history, n, 2))
    valid = np.zeros((history, n), bool)
    for j, a in enumerate(keep):
        xy[:, j] = a.track.xy[idx]
        heading[:, j] = a.track.heading[idx]
        vel[:, j] = a.track.velocity[idx]
        valid[:, j] = a.track.valid[idx] & (np.arange(lo, frame + 1) >= 0)
    return AgentsHistory(
        ids=tuple(a.id for a in keep),
        types=tuple(a.type for a in keep),
        sizes=np.array([[a.length, a.width] for a in keep]).reshape(n, 2),
        xy=xy,
        heading=wrap_angle(heading),
        velocity=vel,
        valid=valid,
    )


def observation_from_log(scene: Scene, frame: int, ego_states: np.ndarray | None = None) -> Observation:
    """The observation a planner would get at ``frame`` if everything followed the log."""
    if ego_states is None:
        ego_states = ego_states_from_log(scene)
    idx = np.clip(np.arange(frame - HISTORY_FRAMES + 1, frame + 1), 0, scene.num_frames - 1)
    return Observation(
        tick=frame - scene.start_frame,
        time_s=(frame - scene.start_frame) * DT,
        ego_history=ego_states[idx],
        agents=agents_history_from_log(scene, frame),
        traffic_lights=scene.light_states(frame),
        map=scene.map,
        route=scene.route,
        ego_spec=scene.ego_spec,
    )
