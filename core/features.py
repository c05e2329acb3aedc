"""Observation -> ego-centric model tensors (padded, masked), and model units <-> world poses.

Frame: origin at the ego rear axle at t=0, x along the ego heading. Context slot 0 is the ego;
slots 1.. are the nearest other agents (within ``radius``), so the first ``A`` context slots are
exactly the generated agents (index 0 = ego). Shapes use the legend of ``core.datatypes``.

Model units of a generated trajectory ``x (..., A, T, D)``, D = 4, for agent j at future frame k
(time tau = (k + 1) * DT): the pose in the agent's OWN frame at t=0 (ego: rear axle; agents: box
centre), minus its constant-velocity extrapolation, divided by a scale growing with time::

    x[..., 0] = (x_local - v_lon * tau) / s(tau)      s(tau) = traj_scale_base + traj_scale_rate * tau
    x[..., 1] = (y_local - v_lat * tau) / s(tau)
    x[..., 2] = k (cos(dpsi) - 1),  x[..., 3] = k sin(dpsi)          k = heading_scale

so zero in model units means "keep going at the current velocity", and the transform is a fixed
per-element affine map given the current state (conditioning is unaffected by it).
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, fields
from types import SimpleNamespace
from typing import TYPE_CHECKING, NamedTuple

import numba
import numpy as np

from .datatypes import (
    DT,
    FUTURE_FRAMES,
    HISTORY_FRAMES,
    AgentType,
    EgoSpec,
    LightState,
    MapData,
    Observation,
    Scene,
    StateIndex,
)
from .geometry import project_to_polyline, to_local, wrap_angle
from .observation import ego_states_from_log, observation_from_log

if TYPE_CHECKING:  # annotations only: torch is imported where a tensor is made (_torch)
    import torch

AGENT_TYPES = tuple(AgentType)
LIGHT_SLOTS = (None, LightState.GREEN, LightState.YELLOW, LightState.RED, LightState.UNKNOWN)
AGENT_FRAME_DIM = 7  # x, y, cos, sin, vx, vy, valid
AGENT_ATTR_DIM = 3 + len(AGENT_TYPES)  # length, width, is_ego, type one-hot
LANE_POINT_DIM = 6  # x, y, cos, sin, left width, right width
LANE_ATTR_DIM = 4 + len(LIGHT_SLOTS)  # speed limit, has limit, on route, connector, light one-hot
ROUTE_POINT_DIM = 4  # x, y, cos, sin


def _torch():
    """torch, imported on first use (1.1-1.5 s): numpy features, their cues and ``to_world`` / ``from_world`` of
    numpy arrays never import it."""
    import torch  # lazy: torch (the planner's per-tick path: build_features(numpy=True) and its cues)

    return torch


@dataclass(frozen=True)
class FeatureConfig:
    num_context_agents: int = 32  # other agents kept as context (nearest first)
    num_generated_agents: int = 10  # other agents generated jointly with the ego
    radius: float = 100.0  # [m] agents, lanes and route kept within this distance of the ego
    history_frames: int = HISTORY_FRAMES  # H
    future_frames: int = FUTURE_FRAMES  # T
    num_lanes: int = 48  # L lane segments (nearest first)
    lane_points: int = 10  # P points per lane segment
    lane_segment_length: float = 25.0  # [m] lanes are cut into segments of at most this length
    num_route: int = 4  # route tokens
    route_points: int = 10  # points per route token
    route_behind: float = 20.0  # [m] route kept behind the ego
    pos_scale: float = 50.0  # [m] context positions are divided by this
    vel_scale: float = 10.0  # [m/s]
    size_scale: float = 5.0  # [m] agent sizes and lane widths
    speed_limit_scale: float = 20.0  # [m/s]
    traj_scale_base: float = 0.5  # [m] s(tau) at tau = 0
    traj_scale_rate: float = 1.0  # [m/s] growth of s(tau)
    # heading channels are multiplied by this (weighs heading against position in the x0 loss). 1.0:
    # every generator so far was trained with 1.0 (until 2026-12-15 ``from_world`` left the factor out
    # while ``to_world`` divided by the then-default 4.0, which shrank decoded heading changes ~4x).
    heading_scale: float = 1.0
    state_dim: int = 4  # D

    @property
    def num_agents(self) -> int:
        """A: generated agents including the ego."""
        return self.num_generated_agents + 1


@dataclass(frozen=True)
class Features:
    """Model inputs with a batch dim B (float32 tensors unless noted; numpy arrays of the same shapes and dtypes
    from ``build_features(numpy=True)``, which the cues, ``to_world`` and ``from_world`` take too).

    agents (B, 1 + Nc, H, 7), agents_attr (B, 1 + Nc, 7), agents_mask (B, 1 + Nc) bool;
    lanes (B, L, P, 6), lanes_attr (B, L, 9), lanes_mask (B, L) bool;
    route (B, R, P, 4), route_mask (B, R) bool;
    gen_current (B, A, 5) [x, y, heading, v_lon, v_lat] of each generated agent at t=0 (ego frame,
    m, rad, m/s in the agent's own frame); gen_mask (B, A) bool (padding slots False);
    gen_sizes (B, A, 2) [length, width] m; gen_types (B, A) long (index into AgentType, ego = vehicle);
    origin (B, 3) world pose [x, y, heading] of the ego rear axle; gen_ids: per batch row, A ids
    ("ego" first, "" for padding).
    """

    agents: torch.Tensor
    agents_attr: torch.Tensor
    agents_mask: torch.Tensor
    lanes: torch.Tensor
    lanes_attr: torch.Tensor
    lanes_mask: torch.Tensor
    route: torch.Tensor
    route_mask: torch.Tensor
    gen_current: torch.Tensor
    gen_mask: torch.Tensor
    gen_sizes: torch.Tensor
    gen_types: torch.Tensor
    origin: torch.Tensor
    gen_ids: tuple[tuple[str, ...], ...] = ()

    @property
    def batch_size(self) -> int:
        return self.agents.shape[0]

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "gen_ids"}

    def to(self, device) -> Features:  # tensors only
        return Features(**{k: v.to(device) for k, v in self.tensors().items()}, gen_ids=self.gen_ids)

    def select(self, idx: torch.Tensor) -> Features:
        """The batch rows ``idx`` (a 1-D long tensor), in that order."""
        ids = tuple(self.gen_ids[i] for i in idx.tolist()) if self.gen_ids else ()
        return Features(**{k: v[idx] for k, v in self.tensors().items()}, gen_ids=ids)


def collate(items: list[Features]) -> Features:
    """Concatenate along the batch dim (tensors or numpy arrays)."""
    keys = items[0].tensors().keys()
    cat = _ops(items[0].agents).cat
    out = {k: cat([getattr(f, k) for f in items]) for k in keys}
    return Features(**out, gen_ids=tuple(i for f in items for i in f.gen_ids))


# ----------------------------------------------------------------------------- lanes (cached per map)


@dataclass(frozen=True)
class _LaneTable:
    """World-frame lane segments of one map: points (S, P, 6), attrs (S, 4), lane ids (S,)."""

    points: np.ndarray
    attrs: np.ndarray
    lane_ids: tuple[str, ...]


_LANE_CACHE: dict[tuple[int, int, float], tuple[MapData, _LaneTable]] = {}


def _lane_table(map_data: MapData, cfg: FeatureConfig) -> _LaneTable:
    key = (id(map_data), cfg.lane_points, cfg.lane_segment_length)
    hit = _LANE_CACHE.get(key)
    if hit is not None and hit[0] is map_data:
        return hit[1]
    pts, attrs, ids = [], [], []
    for lane in map_data.lanes.values():
        cl = np.asarray(lane.centerline, float)
        if len(cl) < 2:
            continue
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(cl, axis=0), axis=-1))])
        total = max(cum[-1], 1e-3)
        n_seg = max(int(np.ceil(total / cfg.lane_segment_length)), 1)
        s = np.linspace(0.0, total, n_seg * (cfg.lane_points - 1) + 1)
        xy = np.stack([np.interp(s, cum, cl[:, 0]), np.interp(s, cum, cl[:, 1])], -1)
        d = np.gradient(xy, axis=0)
        head = np.arctan2(d[:, 1], d[:, 0])
        _, dl = project_to_polyline(xy, np.asarray(lane.left_boundary, float))
        _, dr = project_to_polyline(xy, np.asarray(lane.right_boundary, float))
        per_point = np.stack([xy[:, 0], xy[:, 1], head, np.abs(dl), np.abs(dr)], -1)  # (n, 5)
        limit = lane.speed_limit
        attr = [limit or 0.0, float(limit is not None), 0.0, float(lane.is_connector)]
        for k in range(n_seg):
            seg = per_point[k * (cfg.lane_points - 1) : (k + 1) * (cfg.lane_points - 1) + 1]
            pts.append(seg)
            attrs.append(attr)
            ids.append(lane.id)
    table = _LaneTable(
        points=np.asarray(pts, float).reshape(-1, cfg.lane_points, 5),
        attrs=np.asarray(attrs, float).reshape(-1, 4),
        lane_ids=tuple(ids),
    )
    if len(_LANE_CACHE) > 64:
        _LANE_CACHE.clear()
    _LANE_CACHE[key] = (map_data, table)
    return table


def _route_polyline(obs: Observation) -> np.ndarray | None:
    parts = [np.asarray(obs.map.lanes[r].centerline, float) for r in obs.route if r in obs.map.lanes]
    if not parts:
        return None
    line = np.concatenate(parts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(line, axis=0), axis=-1) > 1e-3])
    line = line[keep]
    return line if len(line) >= 2 else None


# ----------------------------------------------------------------------------- features


def _ego_frame(obs: Observation) -> tuple[np.ndarray, float]:
    st = obs.ego_state
    return np.array([st[StateIndex.X], st[StateIndex.Y]]), float(st[StateIndex.HEADING])


def build_features(obs: Observation, cfg: FeatureConfig = FeatureConfig(), numpy: bool = False) -> Features:
    """Ego-centric features at the observation's current frame (batch of 1). ``numpy``: as numpy arrays (the same
    values, shapes and dtypes), built without importing torch (the planner's per-tick path runs on numpy)."""
    oxy, oh = _ego_frame(obs)
    c, s = np.cos(oh), np.sin(oh)
    H, nc, A = cfg.history_frames, cfg.num_context_agents, cfg.num_agents

    # 1. agents: ego history (rear axle) + nearest others (box centres)
    eh = obs.ego_history[-H:]
    ego_vw = np.stack(
        [
            np.cos(eh[:, StateIndex.HEADING]) * eh[:, StateIndex.VX]
            - np.sin(eh[:, StateIndex.HEADING]) * eh[:, StateIndex.VY],
            np.sin(eh[:, StateIndex.HEADING]) * eh[:, StateIndex.VX]
            + np.cos(eh[:, StateIndex.HEADING]) * eh[:, StateIndex.VY],
        ],
        -1,
    )  # (H, 2) world
    ag = obs.agents
    now_xy = ag.xy[-1] if ag.num_agents else np.zeros((0, 2))
    dist = np.linalg.norm(now_xy - oxy, axis=-1) if ag.num_agents else np.zeros(0)
    cand = np.nonzero(ag.valid[-1] & (dist <= cfg.radius))[0] if ag.num_agents else np.zeros(0, int)
    order = cand[np.argsort(dist[cand], kind="stable")][:nc]

    n = 1 + len(order)
    xy = np.zeros((n, H, 2))
    head = np.zeros((n, H))
    vel = np.zeros((n, H, 2))
    valid = np.zeros((n, H), bool)
    xy[0], head[0], vel[0], valid[0] = eh[:, :2], eh[:, StateIndex.HEADING], ego_vw, True
    if len(order):
        xy[1:] = ag.xy[-H:, order].transpose(1, 0, 2)
        head[1:] = ag.heading[-H:, order].T
        vel[1:] = ag.velocity[-H:, order].transpose(1, 0, 2)
        valid[1:] = ag.valid[-H:, order].T
    lxy = to_local(xy, oxy, oh)  # (n, H, 2)
    lh = head - oh
    lv = np.stack([c * vel[..., 0] + s * vel[..., 1], -s * vel[..., 0] + c * vel[..., 1]], -1)
    frames = np.concatenate(
        [lxy / cfg.pos_scale, np.cos(lh)[..., None], np.sin(lh)[..., None], lv / cfg.vel_scale, valid[..., None]], -1
    )
    frames[~valid] = 0.0
    agents = np.zeros((1 + nc, H, AGENT_FRAME_DIM), np.float32)
    agents[:n] = frames
    attr = np.zeros((1 + nc, AGENT_ATTR_DIM), np.float32)
    types = [AgentType.VEHICLE] + [ag.types[i] for i in order]
    sizes = np.concatenate([[[obs.ego_spec.length, obs.ego_spec.width]], ag.sizes[order].reshape(-1, 2)])
    attr[:n, 0:2] = sizes / cfg.size_scale
    attr[0, 2] = 1.0
    attr[np.arange(n), 3 + np.array([AGENT_TYPES.index(t) for t in types])] = 1.0
    agents_mask = np.zeros(1 + nc, bool)
    agents_mask[:n] = True

    # generated agents: the first A context slots
    na = min(n, A)
    v_own = np.stack(
        [
            np.cos(head[:, -1]) * vel[:, -1, 0] + np.sin(head[:, -1]) * vel[:, -1, 1],
            -np.sin(head[:, -1]) * vel[:, -1, 0] + np.cos(head[:, -1]) * vel[:, -1, 1],
        ],
        -1,
    )  # (n, 2) velocity in each agent's own frame
    gen_current = np.zeros((A, 5), np.float32)
    gen_current[:na, 0:2] = lxy[:na, -1]
    gen_current[:na, 2] = wrap_angle(lh[:na, -1])
    gen_current[:na, 3:5] = v_own[:na]
    gen_current[0, :3] = 0.0
    gen_mask = np.zeros(A, bool)
    gen_mask[:na] = True
    gen_sizes = np.zeros((A, 2), np.float32)
    gen_sizes[:na] = sizes[:na]
    gen_types = np.zeros(A, np.int64)
    gen_types[:na] = [AGENT_TYPES.index(t) for t in types[:na]]
    gen_ids = ("ego",) + tuple(ag.ids[i] for i in order[: na - 1]) + ("",) * (A - na)

    # 2. lanes: nearest segments within the radius
    table = _lane_table(obs.map, cfg)
    lanes = np.zeros((cfg.num_lanes, cfg.lane_points, LANE_POINT_DIM), np.float32)
    lanes_attr = np.zeros((cfg.num_lanes, LANE_ATTR_DIM), np.float32)
    lanes_mask = np.zeros(cfg.num_lanes, bool)
    if len(table.points):
        pxy = to_local(table.points[..., :2], oxy, oh)  # (S, P, 2)
        dmin = np.linalg.norm(pxy, axis=-1).min(-1)
        sel = np.nonzero(dmin <= cfg.radius)[0]
        sel = sel[np.argsort(dmin[sel], kind="stable")][: cfg.num_lanes]
        k = len(sel)
        ph = table.points[sel, :, 2] - oh
        lanes[:k] = np.concatenate(
            [
                pxy[sel] / cfg.pos_scale,
                np.cos(ph)[..., None],
                np.sin(ph)[..., None],
                table.points[sel, :, 3:5] / cfg.size_scale,
            ],
            -1,
        )
        route = set(obs.route)
        ids = [table.lane_ids[i] for i in sel]
        lanes_attr[:k, 0] = table.attrs[sel, 0] / cfg.speed_limit_scale
        lanes_attr[:k, 1] = table.attrs[sel, 1]
        lanes_attr[:k, 2] = [float(i in route) for i in ids]
        lanes_attr[:k, 3] = table.attrs[sel, 3]
        slot = [
            LIGHT_SLOTS.index(obs.traffic_lights.get(i)) if obs.traffic_lights.get(i) in LIGHT_SLOTS else 0 for i in ids
        ]
        lanes_attr[np.arange(k), 4 + np.array(slot, int)] = 1.0
        lanes_mask[:k] = True

    # 3. route: the route polyline from route_behind behind the ego to the radius ahead
    route_t = np.zeros((cfg.num_route, cfg.route_points, ROUTE_POINT_DIM), np.float32)
    route_mask = np.zeros(cfg.num_route, bool)
    line = _route_polyline(obs)
    if line is not None:
        s_all, _ = project_to_polyline(oxy[None], line)
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=-1))])
        lo = float(np.clip(s_all[0] - cfg.route_behind, 0.0, cum[-1]))
        hi = float(np.clip(s_all[0] + cfg.radius, 0.0, cum[-1]))
        if hi - lo > 1.0:
            m = cfg.num_route * cfg.route_points
            ss = np.linspace(lo, hi, m)
            rxy = np.stack([np.interp(ss, cum, line[:, 0]), np.interp(ss, cum, line[:, 1])], -1)
            d = np.gradient(rxy, axis=0)
            rh = np.arctan2(d[:, 1], d[:, 0]) - oh
            rl = to_local(rxy, oxy, oh)
            route_t[:] = np.concatenate([rl / cfg.pos_scale, np.cos(rh)[:, None], np.sin(rh)[:, None]], -1).reshape(
                cfg.num_route, cfg.route_points, ROUTE_POINT_DIM
            )
            route_mask[:] = True

    arrays = dict(
        agents=agents,
        agents_attr=attr,
        agents_mask=agents_mask,
        lanes=lanes,
        lanes_attr=lanes_attr,
        lanes_mask=lanes_mask,
        route=route_t,
        route_mask=route_mask,
        gen_current=gen_current,
        gen_mask=gen_mask,
        gen_sizes=gen_sizes,
        gen_types=gen_types,
        origin=np.array([oxy[0], oxy[1], oh], np.float64),
    )
    if numpy:
        return Features(**{k: v[None] for k, v in arrays.items()}, gen_ids=(gen_ids,))
    torch = _torch()
    return Features(**{k: torch.from_numpy(v)[None] for k, v in arrays.items()}, gen_ids=(gen_ids,))


# ----------------------------------------------------------------------------- array ops of the cues


def _np_clamp(x: np.ndarray, lo=None, hi=None) -> np.ndarray:
    """torch's clamp, min(max(x, lo), hi), which keeps x (its sign of zero, NaN) where it is not beyond a bound:
    np.clip turns -0.0 into 0.0."""
    if lo is not None:
        x = np.where(x < lo, x.dtype.type(lo), x)
    if hi is not None:
        x = np.where(x > hi, x.dtype.type(hi), x)
    return x


def _np_norm2(v: np.ndarray) -> np.ndarray:
    """torch's CPU ``norm(dim=-1)`` of float32 2-vectors (..., 2): its AVX2 and AVX-512 kernels contract the
    accumulation into an FMA, sqrt(fma(y, y, x * x)), which differs from sqrt(x * x + y * y) in the last bit of
    6-8% (its DEFAULT kernel, ATEN_CPU_CAPABILITY=default, does not contract: numpy then differs there). numpy
    has no FMA: the sum is taken in float64 (y * y is exact there) and rounded to odd, which makes its rounding
    to float32 the correctly rounded FMA (53 >= 24 + 2 bits)."""
    a = (v[..., 0] * v[..., 0]).astype(np.float64)
    y = v[..., 1].astype(np.float64)
    b = y * y
    s = a + b
    z = s - a
    err = (a - (s - z)) + (b - z)  # TwoSum: a + b == s + err exactly
    bits = s.view(np.int64)  # s >= 0: one int step is one float64 step
    bits = bits + ((err > 0).astype(np.int64) - (err < 0)) * (~bits & 1)  # inexact and even: to the odd neighbour
    return np.sqrt(bits.view(np.float64).astype(np.float32))


def _np_min(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i = x.argmin(-1)  # the first minimum, as torch's
    return np.take_along_axis(x, i[..., None], -1)[..., 0], i


# The ops of the agent cues that torch and numpy spell differently: the cues are written once, for tensors and
# numpy arrays alike; each numpy op is bitwise torch's CPU op on these inputs (tests/test_features.py).
_NUMPY_OPS = SimpleNamespace(
    cat=np.concatenate,
    stack=np.stack,
    ones_like=np.ones_like,
    cast=lambda x, like: x.astype(like.dtype),
    where=lambda cond, x, fill: np.where(cond, x, x.dtype.type(fill)),
    clamp=_np_clamp,
    norm=_np_norm2,
    min=_np_min,  # (values, indices) over the last dim
    argmin=lambda x: x.argmin(-1, keepdims=True),
    gather=lambda x, dim, idx: np.take_along_axis(x, idx, dim),
    expand=np.broadcast_to,
    arange=lambda n, like: np.arange(n),
)


@functools.cache
def _torch_ops() -> SimpleNamespace:
    torch = _torch()
    return SimpleNamespace(
        cat=torch.cat,
        stack=torch.stack,
        ones_like=torch.ones_like,
        cast=lambda x, like: x.to(like.dtype),
        where=lambda cond, x, fill: torch.where(cond, x, torch.full_like(x, fill)),
        clamp=lambda x, lo=None, hi=None: x.clamp(lo, hi),
        norm=lambda v: v.norm(dim=-1),
        min=lambda x: x.min(-1),
        argmin=lambda x: x.argmin(-1, keepdim=True),
        gather=lambda x, dim, idx: x.gather(dim, idx),
        expand=lambda x, shape: x.expand(shape),
        arange=lambda n, like: torch.arange(n, device=like.device),
    )


def _ops(x) -> SimpleNamespace:
    """The ops for x's kind: numpy's for an ndarray (torch is not imported then), else torch's."""
    return _NUMPY_OPS if isinstance(x, np.ndarray) else _torch_ops()


# ----------------------------------------------------------------------------- derived agent features

DERIVED_AGENT_DIM = 9  # see derived_agent_features


def derived_agent_features(feats: Features, cfg: FeatureConfig = FeatureConfig(), num_agents: int | None = None):
    """Per context agent, cues a linear layer cannot read off ``pos_scale``-normalised history (B, Na, 9).

    Computed from the feature tensors themselves (so cached training clips need no rebuild, and the result is
    exactly as invariant to world-frame moves as the features are; numpy features give the same bits in numpy):

    0-1  ego-frame position at t=0 in metres / 10, clipped to +-6 (fine resolution near the ego)
    2    longitudinal acceleration over the last second (own heading; m/s^2, clipped to +-5; 0 if
         the agent was not seen a second ago)
    3    own speed minus the ego's speed (m/s / 5)
    4    signed lateral offset from the nearest heading-compatible lane centreline (m, clipped to
         +-3; + is left of the lane direction)
    5    heading relative to that lane (sin)
    6    lateral velocity relative to that lane (m/s / 2, + to the left)
    7    1 if such a lane point exists within 6 m, else 0 (then 4-6 are 0)
    8    1 for a valid agent
    """
    xp = _ops(feats.agents)
    na = feats.agents.shape[1] if num_agents is None else num_agents
    ag = feats.agents[:, :na]  # (B, Na, H, 7)
    cur = ag[:, :, -1]  # (B, Na, 7)
    valid = xp.cast(feats.agents_mask[:, :na], ag)  # (B, Na)
    pos = cur[..., 0:2] * cfg.pos_scale  # (B, Na, 2) m
    c, s = cur[..., 2], cur[..., 3]
    vel = cur[..., 4:6] * cfg.vel_scale  # (B, Na, 2) m/s, ego frame
    v_lon = vel[..., 0] * c + vel[..., 1] * s  # (B, Na)
    lag = min(10, ag.shape[2] - 1)
    old = ag[:, :, -1 - lag]
    v_old = (old[..., 4] * old[..., 2] + old[..., 5] * old[..., 3]) * cfg.vel_scale
    seen = old[..., 6] > 0.5
    acc = xp.where(seen, (v_lon - v_old) / (lag * DT), 0.0)
    rel_v = v_lon - v_lon[:, :1]

    lanes = feats.lanes  # (B, L, P, 6)
    B, L, P, _ = lanes.shape
    lp = lanes[..., 0:2].reshape(B, 1, L * P, 2) * cfg.pos_scale
    lc, ls = lanes[..., 2].reshape(B, 1, L * P), lanes[..., 3].reshape(B, 1, L * P)
    lmask = xp.expand(feats.lanes_mask[:, None, :, None], (B, 1, L, P)).reshape(B, 1, L * P)
    d = pos[:, :, None, :] - lp  # (B, Na, LP, 2)
    dist = xp.norm(d)  # (B, Na, LP)
    compatible = (c[..., None] * lc + s[..., None] * ls) > 0.5
    cost = xp.where(lmask & compatible, dist, 1e6)
    best = xp.argmin(cost)  # (B, Na, 1)
    near = xp.gather(cost, -1, best)[..., 0] < 6.0  # (B, Na)
    dx, dy = xp.gather(d[..., 0], -1, best)[..., 0], xp.gather(d[..., 1], -1, best)[..., 0]
    bc = xp.gather(xp.expand(lc, dist.shape), -1, best)[..., 0]
    bs = xp.gather(xp.expand(ls, dist.shape), -1, best)[..., 0]
    off = -bs * dx + bc * dy
    rel_head = s * bc - c * bs
    v_lat = -bs * vel[..., 0] + bc * vel[..., 1]
    nf = xp.cast(near, ag)
    out = xp.stack(
        [
            xp.clamp(pos[..., 0] / 10.0, -6, 6),
            xp.clamp(pos[..., 1] / 10.0, -6, 6),
            xp.clamp(acc, -5, 5),
            rel_v / 5.0,
            xp.clamp(off, -3, 3) * nf,
            rel_head * nf,
            xp.clamp(v_lat / 2.0, -3, 3) * nf,
            nf,
            xp.ones_like(nf),
        ],
        -1,
    )
    return out * valid[..., None]  # (B, Na, 9)


STOP_LINE_DIM = 7  # see stop_line_features
STOP_LINE_LATERAL = 2.0  # [m] a signalised lane's entry counts when it lies this close to an agent's heading line
STOP_LINE_RANGE = 80.0  # [m] ... and at most this far ahead of its front bumper
_EGO_REAR_AXLE_TO_CENTER = EgoSpec().rear_axle_to_center  # [m] the ego's feature row is its rear axle


class _AgentsNow(NamedTuple):
    """The context agents' state at t = 0 in metres and m/s, ego frame (each (B, Na), pos (B, Na, 2); tensors or
    numpy arrays, as the features)."""

    valid: torch.Tensor
    pos: torch.Tensor
    c: torch.Tensor  # heading cos
    s: torch.Tensor  # heading sin
    speed: torch.Tensor
    v_lon: torch.Tensor  # speed along the heading, >= 0
    length: torch.Tensor
    width: torch.Tensor
    front: torch.Tensor  # feature row -> front bumper along the heading (the ego's row is its rear axle)


def _agents_now(feats: Features, cfg: FeatureConfig, na: int) -> _AgentsNow:
    xp = _ops(feats.agents)
    cur = feats.agents[:, :na, -1]  # (B, Na, 7)
    c, s = cur[..., 2], cur[..., 3]
    vel = cur[..., 4:6] * cfg.vel_scale
    length = feats.agents_attr[:, :na, 0] * cfg.size_scale
    half = length / 2
    return _AgentsNow(
        valid=feats.agents_mask[:, :na],
        pos=cur[..., 0:2] * cfg.pos_scale,
        c=c,
        s=s,
        speed=xp.norm(vel),
        v_lon=xp.clamp(vel[..., 0] * c + vel[..., 1] * s, 0.0),
        length=length,
        width=feats.agents_attr[:, :na, 1] * cfg.size_scale,
        front=xp.cat([half[:, :1] + _EGO_REAR_AXLE_TO_CENTER, half[:, 1:]], 1),
    )


def stop_line_features(feats: Features, cfg: FeatureConfig = FeatureConfig(), num_agents: int | None = None):
    """Per context agent, its next signalised stop line ahead (B, Na, 7): the cue a yellow light's stop-or-go
    choice turns on, which attention over 2.5 m-spaced lane points reads only coarsely.

    The stop line is the nearest point of a lane segment that carries a light state (green, yellow, red or
    unknown) in front of the agent's front bumper, within ``STOP_LINE_LATERAL`` of its heading line and
    ``STOP_LINE_RANGE`` ahead, on a lane whose direction agrees with the agent's (cos > 0.5). The nearest
    such point is the entry of the signalised connector (later points of it lie further on). The front
    bumper is the box centre plus half the length; for the ego (slot 0, a rear-axle row) the default
    ``EgoSpec``'s rear axle -> centre offset is added too.

    0    1 if there is such a point, else 0 (then 1-6 are 0)
    1    distance from the front bumper to it (m / 50)
    2    time to it at the current speed (s / 5, clipped to 3; speeds below 0.5 m/s count as 0.5)
    3    deceleration that stops the agent there, v^2 / (2 max(d, 1 m)) (m/s^2 / 5, clipped to 3)
    4-6  that lane's light: green, yellow, red (all 0 for unknown)
    """
    xp = _ops(feats.agents)
    na = feats.agents.shape[1] if num_agents is None else num_agents
    now = _agents_now(feats, cfg, na)
    valid, pos, c, s, v_lon, half = now.valid, now.pos, now.c, now.s, now.v_lon, now.front

    lanes, attr = feats.lanes, feats.lanes_attr  # (B, L, P, 6), (B, L, 9)
    B, L, P, _ = lanes.shape
    light = attr[..., 5:8]  # (B, L, 3) green, yellow, red one-hot
    signalised = (attr[..., 5:9].sum(-1) > 0.5) & feats.lanes_mask  # (B, L)
    lp = lanes[..., 0:2].reshape(B, 1, L * P, 2) * cfg.pos_scale
    lc, ls = lanes[..., 2].reshape(B, 1, L * P), lanes[..., 3].reshape(B, 1, L * P)
    d = lp - pos[:, :, None, :]  # (B, Na, LP, 2)
    lon = d[..., 0] * c[..., None] + d[..., 1] * s[..., None] - half[..., None]  # ahead of the front bumper
    lat = -d[..., 0] * s[..., None] + d[..., 1] * c[..., None]
    ok = (
        xp.expand(signalised[:, None, :, None], (B, 1, L, P)).reshape(B, 1, L * P)
        & ((c[..., None] * lc + s[..., None] * ls) > 0.5)
        & (lon >= 0.0)
        & (lon <= STOP_LINE_RANGE)
        & (abs(lat) <= STOP_LINE_LATERAL)
    )  # (B, Na, LP)
    dist, best = xp.min(xp.where(ok, lon, 1e6))  # (B, Na) m, point index
    found = (dist < 1e5) & valid  # (B, Na)
    dd = xp.clamp(dist, None, STOP_LINE_RANGE)
    lane_of = best // P  # (B, Na)
    lt = xp.gather(light, 1, xp.expand(lane_of[..., None], (B, na, 3)))  # (B, Na, 3)
    t = dd / xp.clamp(v_lon, 0.5)
    decel = v_lon**2 / (2 * xp.clamp(dd, 1.0))
    out = xp.cat(
        [
            xp.ones_like(dd)[..., None],
            (dd / 50.0)[..., None],
            xp.clamp(t / 5.0, None, 3.0)[..., None],
            xp.clamp(decel / 5.0, None, 3.0)[..., None],
            lt,
        ],
        -1,
    )  # (B, Na, 7)
    return out * xp.cast(found[..., None], out)


BOTTLENECK_DIM = 6  # see bottleneck_features
BOTTLENECK_MARGIN = 0.5  # [m] a stationary object counts when its box comes this close to the ego's width
BOTTLENECK_RANGE = 80.0  # [m] ... at most this far ahead of the ego's front bumper
BOTTLENECK_LATERAL = 10.0  # [m] an agent counts as passing it when it lies this close to the agent's heading line
BOTTLENECK_STATIONARY = 0.5  # [m/s] speed under which an agent is a stationary object


def bottleneck_features(feats: Features, cfg: FeatureConfig = FeatureConfig(), num_agents: int | None = None):
    """Per context agent, its timing against the ego's bottleneck (B, Na, 6): who reaches the first stationary
    object in the ego's path first, the ego or this agent (a parked car reaching into the ego lane that an
    oncoming car must pass too; a stopped car ahead). Attention reads positions and speeds of single tokens
    well, but this is a distance between two other tokens over a speed; computed from the feature tensors (or
    numpy arrays), like the other cues.

    The bottleneck is the nearest stationary (speed < ``BOTTLENECK_STATIONARY``) context agent whose box,
    taken as aligned with the ego, comes within ``BOTTLENECK_MARGIN`` of the ego's width laterally and lies
    ahead of the ego's front bumper, at most ``BOTTLENECK_RANGE``. For each agent that is ahead of its own
    front bumper and within ``BOTTLENECK_LATERAL`` of its heading line, moving (the ego always counts):

    0    1 if there is a bottleneck and the agent approaches it this way, else 0 (then 1-5 are 0)
    1    the agent's time to it: distance from its front bumper to the bottleneck's near end along its
         heading over its speed (s / 5, clipped to 3; speeds below 0.5 m/s count as 0.5)
    2    that time minus the ego's (s / 5, clipped to +-3): < 0 when the agent gets there first
    3    that distance (m / 50)
    4    the ego's time to it (s / 5, clipped to 3)
    5    how far the bottleneck's box reaches into the ego's corridor: ego half-width + margin - its lateral
         gap to the ego's heading line (m, clipped to [0, 3])
    """
    xp = _ops(feats.agents)
    na = feats.agents.shape[1] if num_agents is None else num_agents
    valid, pos, c, s, speed, v_lon, length, width, front = _agents_now(feats, cfg, na)
    slot = xp.arange(na, pos)[None]  # (1, Na)

    # the bottleneck: nearest stationary box ahead of the ego within its corridor
    d0 = pos - pos[:, :1]  # (B, Na, 2) from the ego's row
    c0, s0 = c[:, :1], s[:, :1]
    lon0 = d0[..., 0] * c0 + d0[..., 1] * s0 - front[:, :1] - length / 2  # ego front bumper -> box near end
    lat0 = -d0[..., 0] * s0 + d0[..., 1] * c0
    reach = width[:, :1] / 2 + BOTTLENECK_MARGIN - (abs(lat0) - width / 2)  # > 0: it intrudes on the corridor
    is_box = valid & (slot > 0) & (speed < BOTTLENECK_STATIONARY)
    ok = is_box & (reach > 0) & (lon0 > 0) & (lon0 <= BOTTLENECK_RANGE)  # (B, Na)
    dist0, j = xp.min(xp.where(ok, lon0, 1e6))  # (B,) m, its slot
    has = dist0 < 1e5  # (B,)
    pj = xp.gather(pos, 1, xp.expand(j[:, None, None], (len(j), 1, 2)))  # (B, 1, 2)
    lj = xp.gather(length, 1, j[:, None])  # (B, 1)
    reach_j = xp.gather(reach, 1, j[:, None])[:, 0]  # (B,)

    # every agent's approach to it
    d = pj - pos  # (B, Na, 2)
    lon = d[..., 0] * c + d[..., 1] * s - front - lj / 2  # agent front bumper -> bottleneck near end
    lat = -d[..., 0] * s + d[..., 1] * c
    t = lon / xp.clamp(v_lon, 0.5)  # (B, Na) s
    t_ego = t[:, :1]
    found = valid & has[:, None] & (lon > 0) & (abs(lat) <= BOTTLENECK_LATERAL)
    found = found & (slot != j[:, None]) & ((slot == 0) | (v_lon >= BOTTLENECK_STATIONARY))  # movers, and the ego
    out = xp.stack(
        [
            xp.ones_like(t),
            xp.clamp(t / 5.0, None, 3.0),
            xp.clamp((t - t_ego) / 5.0, -3.0, 3.0),
            xp.clamp(lon, 0.0) / 50.0,
            xp.expand(xp.clamp(t_ego / 5.0, None, 3.0), t.shape),
            xp.expand(xp.clamp(reach_j, 0.0, 3.0)[:, None], t.shape),
        ],
        -1,
    )  # (B, Na, 6)
    return out * xp.cast(found[..., None], out)


# ----------------------------------------------------------------------------- model units <-> world


def _np(x) -> np.ndarray:
    torch = sys.modules.get("torch")  # a tensor means torch is imported: numpy inputs import nothing
    return x.detach().cpu().numpy() if torch is not None and isinstance(x, torch.Tensor) else np.asarray(x)


def _traj_scale(num_frames: int, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    tau = (np.arange(num_frames) + 1) * DT  # (T,) [s]
    return tau, cfg.traj_scale_base + cfg.traj_scale_rate * tau


def position_scale(num_frames: int, cfg: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """(T,) s(tau): metres per model unit of the position channels at each future frame."""
    return _traj_scale(num_frames, cfg)[1]


def to_world(
    x, feats: Features, cfg: FeatureConfig = FeatureConfig(), agents=None, frames=None, heading: bool = True
) -> np.ndarray:
    """Model units (..., A, T, D) -> world poses (..., A, T, 3) [x, y, heading].

    feats has batch 1 (broadcast over any leading dims) or B matching x's dim -4.
    Ego rows are rear-axle poses, agent rows box centres. T may be shorter than the horizon.
    ``agents`` / ``frames``: index arrays saying which agent rows and frames of the whole (A, T) the rows and
    frames of x are (x is then (..., len(agents), len(frames), D)); ``heading=False`` returns xy (..., 2)
    only. The values are the whole conversion's there: the debugger converts just the xy it logs.
    """
    x = _np(x)
    if x.dtype not in (np.float32, np.float64):
        x = x.astype(np.float64)
    idx = np.arange(x.shape[-2]) if frames is None else np.asarray(frames)
    tau, sc = _traj_scale(int(idx.max()) + 1 if len(idx) else 0, cfg)  # frames in any order
    if frames is not None:
        tau, sc = tau[idx], sc[idx]
    cur = _np(feats.gen_current).astype(np.float64)[..., None, :]  # (B, A, 1, 5)
    org = _np(feats.origin).astype(np.float64)[:, None, None, :]  # (B, 1, 1, 3)
    if cur.shape[0] == 1:
        cur, org = cur[0], org[0]
    if agents is not None:
        cur = cur[..., np.asarray(agents), :, :]
    if not heading and cur.ndim == 3:  # xy of batch-1 features: one pass, the same arithmetic in the same order
        lead = x.shape[:-3]
        out = np.empty((*lead, *x.shape[-3:-1], 2), np.float64)
        c = np.ascontiguousarray(cur[:, 0])  # (A, 5)
        ch, sh = np.cos(c[:, 2]), np.sin(c[:, 2])  # numpy's, as below
        o = org.reshape(3)
        co, so = np.cos(o[2:]), np.sin(o[2:])
        flat = np.ascontiguousarray(x.reshape(-1, *x.shape[-3:]))  # float32 or 64: widened element by element
        _xy_kernel(flat, sc, tau, c, ch, sh, o, co[0], so[0], out.reshape(-1, *out.shape[-3:]))
        return out
    x = x.astype(np.float64)
    lx = x[..., 0] * sc + cur[..., 3] * tau  # (..., A, T) own frame
    ly = x[..., 1] * sc + cur[..., 4] * tau
    ch, sh = np.cos(cur[..., 2]), np.sin(cur[..., 2])
    ex = cur[..., 0] + ch * lx - sh * ly  # ego frame
    ey = cur[..., 1] + sh * lx + ch * ly
    co, so = np.cos(org[..., 2]), np.sin(org[..., 2])
    wx = org[..., 0] + co * ex - so * ey
    wy = org[..., 1] + so * ex + co * ey
    if not heading:
        return np.stack([wx, wy], -1)
    k = cfg.heading_scale
    dpsi = np.arctan2(x[..., 3] / k, x[..., 2] / k + 1.0)
    return np.stack([wx, wy, wrap_angle(cur[..., 2] + dpsi + org[..., 2])], -1)


@numba.njit(cache=True)
def _xy_kernel(x, sc, tau, cur, ch, sh, org, co, so, out):
    """``to_world``'s xy for x (M, A, T, >=2) and batch-1 agents ``cur`` (A, 5), written into out (M, A, T, 2):
    each element through the numpy expressions' operations in their order (bitwise equal, tested), without
    their (M, A, T) temporaries (the debugger converts ~40k points a tick)."""
    m, a, t = x.shape[0], x.shape[1], x.shape[2]
    for i in range(m):
        for j in range(a):
            for k in range(t):
                lx = x[i, j, k, 0] * sc[k] + cur[j, 3] * tau[k]
                ly = x[i, j, k, 1] * sc[k] + cur[j, 4] * tau[k]
                ex = cur[j, 0] + ch[j] * lx - sh[j] * ly
                ey = cur[j, 1] + sh[j] * lx + ch[j] * ly
                out[i, j, k, 0] = org[0] + co * ex - so * ey
                out[i, j, k, 1] = org[1] + so * ex + co * ey


def to_ego_frame(x: torch.Tensor, feats: Features, cfg: FeatureConfig = FeatureConfig()) -> torch.Tensor:
    """Differentiable ``to_world`` in the ego frame at t = 0 (torch in, torch out, same dtype).

    x (B, A, T, D) model units, feats of batch B -> poses (B, A, T, 3) [x, y, heading]: ``to_world``
    with the origin left out (training clips' origins are zero; collisions do not depend on it).
    """
    torch = _torch()
    tau_np, sc_np = _traj_scale(x.shape[-2], cfg)
    tau, sc = (torch.as_tensor(v, dtype=x.dtype, device=x.device) for v in (tau_np, sc_np))
    cur = feats.gen_current.to(x.dtype)[..., None, :]  # (B, A, 1, 5)
    lx = x[..., 0] * sc + cur[..., 3] * tau  # (B, A, T) own frame
    ly = x[..., 1] * sc + cur[..., 4] * tau
    k = cfg.heading_scale
    dpsi = torch.atan2(x[..., 3] / k, x[..., 2] / k + 1.0)
    ch, sh = torch.cos(cur[..., 2]), torch.sin(cur[..., 2])
    return torch.stack([cur[..., 0] + ch * lx - sh * ly, cur[..., 1] + sh * lx + ch * ly, cur[..., 2] + dpsi], -1)


def from_ego_frame(poses: torch.Tensor, current: torch.Tensor, cfg: FeatureConfig = FeatureConfig()) -> torch.Tensor:
    """Inverse of ``to_ego_frame`` (torch): poses (B, A, T, 3) in the ego frame at t = 0 and the agents'
    current states (B, A, 5) [x, y, heading, v_lon, v_lat] -> model units (B, A, T, 4), same dtype."""
    torch = _torch()
    tau_np, sc_np = _traj_scale(poses.shape[-2], cfg)
    tau, sc = (torch.as_tensor(v, dtype=poses.dtype, device=poses.device) for v in (tau_np, sc_np))
    cur = current.to(poses.dtype)[..., None, :]
    ch, sh = torch.cos(cur[..., 2]), torch.sin(cur[..., 2])
    rx, ry = poses[..., 0] - cur[..., 0], poses[..., 1] - cur[..., 1]
    lx, ly = ch * rx + sh * ry, -sh * rx + ch * ry
    dpsi = poses[..., 2] - cur[..., 2]
    k = cfg.heading_scale
    return torch.stack(
        [
            (lx - cur[..., 3] * tau) / sc,
            (ly - cur[..., 4] * tau) / sc,
            k * (torch.cos(dpsi) - 1.0),
            k * torch.sin(dpsi),
        ],
        -1,
    )


def from_world(poses, feats: Features, cfg: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """Inverse of ``to_world``: world poses (..., A, T, 3) -> model units (..., A, T, D), float32."""
    p = _np(poses).astype(np.float64)
    T = p.shape[-2]
    tau, sc = _traj_scale(T, cfg)
    cur = _np(feats.gen_current).astype(np.float64)[..., None, :]
    org = _np(feats.origin).astype(np.float64)[:, None, None, :]
    if cur.shape[0] == 1:
        cur, org = cur[0], org[0]
    co, so = np.cos(org[..., 2]), np.sin(org[..., 2])
    dx, dy = p[..., 0] - org[..., 0], p[..., 1] - org[..., 1]
    ex, ey = co * dx + so * dy, -so * dx + co * dy
    ch, sh = np.cos(cur[..., 2]), np.sin(cur[..., 2])
    rx, ry = ex - cur[..., 0], ey - cur[..., 1]
    lx, ly = ch * rx + sh * ry, -sh * rx + ch * ry
    dpsi = p[..., 2] - org[..., 2] - cur[..., 2]
    k = cfg.heading_scale
    out = np.stack(
        [(lx - cur[..., 3] * tau) / sc, (ly - cur[..., 4] * tau) / sc, k * (np.cos(dpsi) - 1.0), k * np.sin(dpsi)], -1
    )
    return out.astype(np.float32)


# ----------------------------------------------------------------------------- training clips


@dataclass(frozen=True)
class TrainingClip:
    """features (batch 1), target (A, T, D) model units, valid (A, T) bool (loss mask)."""

    features: Features
    target: torch.Tensor
    valid: torch.Tensor


def build_training_clip(
    scene: Scene, frame: int, cfg: FeatureConfig = FeatureConfig(), ego_states: np.ndarray | None = None
) -> TrainingClip:
    """Features at ``frame`` plus the logged joint future over the next T frames."""
    if ego_states is None:
        ego_states = ego_states_from_log(scene)
    obs = observation_from_log(scene, frame, ego_states)
    feats = build_features(obs, cfg)
    A, T = cfg.num_agents, cfg.future_frames
    fut = np.arange(frame + 1, frame + 1 + T)
    inside = fut < scene.num_frames
    fi = np.clip(fut, 0, scene.num_frames - 1)
    poses = np.zeros((A, T, 3))
    valid = np.zeros((A, T), bool)
    poses[0, :, :2] = ego_states[fi, :2]
    poses[0, :, 2] = ego_states[fi, StateIndex.HEADING]
    valid[0] = inside
    for j, aid in enumerate(feats.gen_ids[0][1:], start=1):
        if not aid:
            continue
        tr = scene.agents[scene.agent_index[aid]].track
        poses[j, :, :2] = tr.xy[fi]
        poses[j, :, 2] = tr.heading[fi]
        valid[j] = tr.valid[fi] & inside
    target = from_world(poses, feats, cfg)
    target[~valid] = 0.0
    t = _torch().from_numpy
    return TrainingClip(features=feats, target=t(target), valid=t(valid))
