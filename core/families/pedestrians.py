"""Background pedestrians on the sidewalks beside intersection arms (they never enter the road)."""

from __future__ import annotations

import numpy as np

from ..datatypes import Agent, AgentType
from .common import SIZES, START_FRAME, agent
from .motion import track_from_xy
from .roads import ARM_INBOUND_HEADING, ARMS, IntersectionSpec

SIDEWALK_OFFSET = 2.2  # [m] beyond the outer lane edge


def corner_pedestrians(rng: np.random.Generator, n: int, spec: IntersectionSpec, num_frames: int) -> list[Agent]:
    """n pedestrians walking along arm sidewalks, parallel to the arm, at 0.9-1.5 m/s."""
    out = []
    t = (np.arange(num_frames) - START_FRAME) * 0.1
    for j in range(n):
        arm = ARMS[int(rng.integers(4))]
        h = ARM_INBOUND_HEADING[arm]
        fwd = np.array([np.cos(h), np.sin(h)])
        side = np.array([np.sin(h), -np.cos(h)]) * (1 if rng.random() < 0.5 else -1)
        lateral = spec.lane_width + SIDEWALK_OFFSET
        direction = 1.0 if rng.random() < 0.5 else -1.0
        v = float(rng.uniform(0.9, 1.5))
        along = spec.half_size + float(rng.uniform(8, 40)) - direction * v * t  # distance from the centre
        along = np.maximum(along, spec.half_size + 2.0)  # stop at the corner instead of stepping onto the road
        xy = -along[:, None] * fwd[None] + lateral * side[None]
        sz = float(rng.uniform(*SIZES.pedestrian_size))
        out.append(
            agent(f"walker{j}", AgentType.PEDESTRIAN, (sz, sz), track_from_xy(xy, h if direction > 0 else h + np.pi))
        )
    return out
