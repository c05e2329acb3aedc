"""Ego-state perturbation of training batches: the generator sees the ego off its logged path and learns
the way back.

Why: in closed loop the ego's history is the tracker's, not the log's. A generator trained only on logged
egos has never seen an ego a little off its lane's centre, and extrapolates such a drift instead of
correcting it (``experiments/lateral_drift.py``: in closed loop the sixth generator's ego samples sit 0.7 m
right of the logged path at 4 s on average in ``cut_in`` and ``lead_brake``, and the single-stage
baseline leaves the road in most of those scenes). The
remedy is the one of nuPlan's kinematic augmentor and Diffusion Planner's state perturbation, done here
on the cached feature tensors (so the stored clips are unchanged) with a lateral offset ``e(s)`` along
the logged ego path's arc length ``s``:

* history: ``e`` goes from ``e_start = hold * e0`` (hold ~ U(0, 1)) at the first history frame to ``e0``
  now, with slope ``de/ds = tan(psi0)`` now and 0 at the start (a cubic Hermite in s) - the drift of a
  closed-loop ego, or (hold near 1) an ego that has been off the centre for a while;
* future: ``e`` falls from ``e0`` (slope ``tan(psi0)``) back to 0 (slope 0) over a recovery distance of 2-4
  s at the current speed, and is 0 after it - the logged future, rejoined;
* every pose moves by ``e`` along its logged normal, its heading turns by ``atan(de/ds)`` and its
  velocity gains ``speed * de/ds`` along the normal (the path-frame kinematics, curvature terms left out);
* then the whole scene (agents, lanes, route, the generated agents' current poses) is re-expressed in the
  perturbed ego's frame; the agents' targets are in their own frames and do not change, the ego's (and
  its other outcome's, for the mixture target) are re-encoded against its new current state.

A function of arc length, not time, keeps a stopped ego where it is. Clips whose ego is slower than
``min_speed`` or has moved less than ``min_history_m`` in the history are left alone.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .features import FeatureConfig, Features, from_ego_frame, to_ego_frame


@dataclass(frozen=True)
class PerturbConfig:
    prob: float = 0.5  # share of a batch's clips perturbed
    lateral_m: float = 1.5  # e0 ~ U(-lateral_m, lateral_m) [m], left positive
    heading_rad: float = 0.08  # psi0 ~ U(-heading_rad, heading_rad) against the logged path
    recover_s: tuple[float, float] = (2.0, 4.0)  # [s] recovery, times the current speed ...
    recover_min_m: float = 8.0  # ... but at least this many metres
    hold: tuple[float, float] = (0.0, 1.0)  # e_start / e0 at the first history frame
    min_speed: float = 2.0  # [m/s]
    min_history_m: float = 4.0  # [m]


def _hermite(u: torch.Tensor, e0, m0, e1, m1, length):
    """Cubic Hermite on u in [0, 1] over ``length`` metres: value and slope d/ds."""
    u2, u3 = u * u, u * u * u
    val = (2 * u3 - 3 * u2 + 1) * e0 + (u3 - 2 * u2 + u) * length * m0 + (-2 * u3 + 3 * u2) * e1
    val = val + (u3 - u2) * length * m1
    der = (6 * u2 - 6 * u) * e0 + (3 * u2 - 4 * u + 1) * length * m0 + (-6 * u2 + 6 * u) * e1
    der = der + (3 * u2 - 2 * u) * length * m1
    return val, der / length


def _arc(xy: torch.Tensor) -> torch.Tensor:
    """(..., N, 2) -> (..., N) cumulative arc length from the first point."""
    step = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1)
    return torch.cat([torch.zeros_like(step[..., :1]), step.cumsum(-1)], -1)


def _offset_poses(xy, heading, e, de):
    """Move poses by e along their normals and turn them by atan(de)."""
    n = torch.stack([-torch.sin(heading), torch.cos(heading)], -1)
    return xy + e[..., None] * n, heading + torch.atan(de), n


def _rotate(v, psi):
    """Vectors (B, ..., 2) into a frame turned by psi (B,)."""
    shape = (v.shape[0],) + (1,) * (v.dim() - 2)
    c, s = torch.cos(psi).view(shape), torch.sin(psi).view(shape)
    return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def _rigid(xy, cos, sin, origin, psi):
    """Points and unit headings from the old ego frame into the frame at ``origin`` (B, 2) turned by psi (B,).
    xy (B, ..., 2); cos, sin (B, ...)."""
    new_xy = _rotate(xy - origin.view((xy.shape[0],) + (1,) * (xy.dim() - 2) + (2,)), psi)
    head = _rotate(torch.stack([cos, sin], -1), psi)
    return new_xy, head[..., 0], head[..., 1]


@torch.no_grad()
def perturb_ego(
    feats: Features,
    target: torch.Tensor,
    valid: torch.Tensor,
    other_target: torch.Tensor | None,
    other_valid: torch.Tensor | None,
    gen: torch.Generator,
    pcfg: PerturbConfig = PerturbConfig(),
    cfg: FeatureConfig = FeatureConfig(),
    e0: torch.Tensor | None = None,
    psi0: torch.Tensor | None = None,
    recover_m: torch.Tensor | None = None,
    e_start: torch.Tensor | None = None,
):
    """Perturb each clip's ego as the module says. target / other_target (B, A, T, 4) model units, valid /
    other_valid (B, A, T). ``e0``, ``psi0``, ``recover_m`` and optionally ``e_start`` (B,; default 0) fix the draw
    (tests); rows with e0 = psi0 = 0 are unchanged. Returns (features, target, other_target, applied (B,) bool)."""
    B, dev = target.shape[0], target.device
    ps, vs = cfg.pos_scale, cfg.vel_scale
    hist = feats.agents[:, 0].double()  # (B, H, 7) ego rear axle
    h_xy, h_head = hist[..., 0:2] * ps, torch.atan2(hist[..., 3], hist[..., 2])
    h_vel, h_ok = hist[..., 4:6] * vs, hist[..., 6] > 0.5
    speed_now = feats.gen_current[:, 0, 3].double()
    s_hist = _arc(h_xy)
    s_hist = s_hist - s_hist[:, -1:]  # (B, H), 0 now, negative before
    hist_len = -s_hist[:, 0]

    def uniform(lo, hi):
        return lo + (hi - lo) * torch.rand(B, generator=gen, dtype=torch.float64).to(dev)

    if e0 is None:
        e0 = uniform(-pcfg.lateral_m, pcfg.lateral_m)
        psi0 = uniform(-pcfg.heading_rad, pcfg.heading_rad)
        recover_m = (speed_now * uniform(*pcfg.recover_s)).clamp(min=pcfg.recover_min_m)
        e_start = e0 * uniform(*pcfg.hold)
        chosen = torch.rand(B, generator=gen).to(dev) < pcfg.prob
    else:
        e_start = torch.zeros(B) if e_start is None else e_start
        e0, psi0, recover_m, e_start = (
            torch.as_tensor(v, dtype=torch.float64, device=dev) for v in (e0, psi0, recover_m, e_start)
        )
        chosen = torch.ones(B, dtype=torch.bool, device=dev)
    applied = chosen & (speed_now >= pcfg.min_speed) & (hist_len >= pcfg.min_history_m) & h_ok.all(-1)
    applied = applied & ((e0 != 0) | (psi0 != 0))
    e0 = torch.where(applied, e0, torch.zeros_like(e0))
    e_start = torch.where(applied, e_start, torch.zeros_like(e_start))
    m0 = torch.where(applied, torch.tan(psi0), torch.zeros_like(psi0))
    if not bool(applied.any()):
        return feats, target, other_target, applied

    # history: from (e_start, slope 0) at its first frame to (e0, m0) now
    u = ((s_hist - s_hist[:, :1]) / hist_len.clamp(min=1e-6)[:, None]).clamp(0, 1)
    e_h, de_h = _hermite(u, e_start[:, None], 0.0, e0[:, None], m0[:, None], hist_len.clamp(min=1e-6)[:, None])
    new_xy, new_head, n = _offset_poses(h_xy, h_head, e_h, de_h)
    speed_h = (h_vel * torch.stack([torch.cos(h_head), torch.sin(h_head)], -1)).sum(-1)
    new_vel = h_vel + (speed_h * de_h)[..., None] * n
    origin, psi = new_xy[:, -1], new_head[:, -1]  # the perturbed ego now, in the old frame

    ego_feats = replace(feats, gen_current=feats.gen_current[:, :1].double())

    def future(x):  # the ego's future under the perturbation, in the old frame
        poses = to_ego_frame(x[:, :1].double(), ego_feats, cfg)[:, 0]  # (B, T, 3)
        xy = torch.cat([h_xy[:, -1:], poses[..., :2]], 1)
        s = _arc(xy)[:, 1:]
        uf = (s / recover_m[:, None]).clamp(0, 1)
        e_f, de_f = _hermite(uf, e0[:, None], m0[:, None], 0.0, 0.0, recover_m[:, None])
        return _offset_poses(poses[..., :2], poses[..., 2], e_f, de_f)[:2]

    futures = [future(x) for x in ((target,) if other_target is None else (target, other_target))]

    # re-express everything in the perturbed ego's frame
    agents = feats.agents.double().clone()
    agents[:, 0, :, 0:2] = new_xy / ps
    agents[:, 0, :, 2], agents[:, 0, :, 3] = torch.cos(new_head), torch.sin(new_head)
    agents[:, 0, :, 4:6] = new_vel / vs
    xy, c, s = _rigid(agents[..., 0:2] * ps, agents[..., 2], agents[..., 3], origin, psi)
    seen = agents[..., 6:7] > 0.5
    moved = torch.cat([xy / ps, c[..., None], s[..., None], _rotate(agents[..., 4:6], psi)], -1)
    agents[..., 0:6] = torch.where(seen, moved, agents[..., 0:6])

    def move_polylines(t, mask):
        t = t.double().clone()
        xy, c, s = _rigid(t[..., 0:2] * ps, t[..., 2], t[..., 3], origin, psi)
        moved = torch.cat([xy / ps, c[..., None], s[..., None]], -1)
        m = mask.view(mask.shape + (1,) * (t.dim() - mask.dim()))
        t[..., 0:4] = torch.where(m, moved, t[..., 0:4])
        return t

    lanes = move_polylines(feats.lanes, feats.lanes_mask)
    route = move_polylines(feats.route, feats.route_mask)

    cur = feats.gen_current.double().clone()  # (B, A, 5)
    cxy, cc, cs = _rigid(cur[..., 0:2], torch.cos(cur[..., 2]), torch.sin(cur[..., 2]), origin, psi)
    gm = feats.gen_mask[..., None]
    cur[..., 0:2] = torch.where(gm, cxy, cur[..., 0:2])
    cur[..., 2] = torch.where(feats.gen_mask, torch.atan2(cs, cc), cur[..., 2])
    cur[:, 0, 0:3] = 0.0
    cur[:, 0, 3:5] = _rotate(new_vel[:, -1:], psi)[:, 0]  # own frame = the new ego frame now

    def reencode(x, fut, ok):
        fxy, fhead = fut
        pxy, pc, ps_ = _rigid(fxy, torch.cos(fhead), torch.sin(fhead), origin, psi)
        poses = torch.cat([pxy, torch.atan2(ps_, pc)[..., None]], -1)[:, None]  # (B, 1, T, 3)
        ego = from_ego_frame(poses, cur[:, :1], cfg)[:, 0].to(x.dtype)
        ego = torch.where(ok[:, 0, :, None], ego, torch.zeros_like(ego))
        out = x.clone()
        out[:, 0] = torch.where(applied[:, None, None], ego, x[:, 0])
        return out

    new_target = reencode(target, futures[0], valid)
    new_other = None if other_target is None else reencode(other_target, futures[1], other_valid)

    def pick(new, old):
        m = applied.view((B,) + (1,) * (old.dim() - 1))
        return torch.where(m, new.to(old.dtype), old)

    out = replace(
        feats,
        agents=pick(agents, feats.agents),
        lanes=pick(lanes, feats.lanes),
        route=pick(route, feats.route),
        gen_current=pick(cur, feats.gen_current),
    )
    return out, new_target, new_other, applied
