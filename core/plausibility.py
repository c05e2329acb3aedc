"""Plausibility geometry of generated joint futures: ego-agent box overlap and the ego's distance outside
the lane corridors, on model-unit tensors (torch).

Used twice: as training penalties on the predicted x0 (``collision_penalty``, ``offroad_penalty``,
differentiable, see ``core.train``) and as sampling-time guidance (``Guidance``): every solver step's
x0 estimate is moved a little, in metres, down the gradient of an overlap energy (and back towards the
lanes where that move left them), before the solver uses it. The guidance needs no backpropagation through
the network (its gradients are written out by hand), in the spirit of Diffusion Planner's energy guidance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .datatypes import EgoSpec
from .features import FeatureConfig, Features, position_scale, to_ego_frame

PENALTY_FRAME_STRIDE = 2  # the penalties look at every 2nd frame (0.2 s), for speed
OFFROAD_NEAREST_POINTS = 32  # lane points searched per predicted ego position (with gradients)
COLLISION_CIRCLES = 3  # circles per box along its long axis (inscribed: boxes that do not overlap never pay)


def _box_circles(poses: torch.Tensor, sizes: torch.Tensor, n: int = COLLISION_CIRCLES):
    """Inscribed circles of oriented boxes: poses (..., T, 3) box centres, sizes (..., 2) [length, width]
    -> centres (..., T, n, 2), radii (..., 1, 1)."""
    length, width = sizes[..., 0], sizes[..., 1]
    half = ((length - width).clamp_min(0.0) / 2)[..., None, None]  # (..., 1, 1)
    off = torch.linspace(-1.0, 1.0, n, dtype=poses.dtype, device=poses.device) * half  # (..., 1, n)
    u = torch.stack([torch.cos(poses[..., 2]), torch.sin(poses[..., 2])], -1)  # (..., T, 2)
    centres = poses[..., None, :2] + off[..., None] * u[..., None, :]  # (..., T, n, 2)
    return centres, (torch.minimum(length, width) / 2)[..., None, None]


def _ego_box_pose(rear: torch.Tensor, ego: EgoSpec) -> torch.Tensor:
    """Ego rear-axle poses (..., 3) -> box-centre poses (..., 3)."""
    h = rear[..., 2]
    off = ego.rear_axle_to_center
    return torch.stack([rear[..., 0] + off * torch.cos(h), rear[..., 1] + off * torch.sin(h), h], -1)


def collision_penalty(x0_hat: torch.Tensor, feats: Features, valid: torch.Tensor, cfg: FeatureConfig = FeatureConfig(),
                      ego: EgoSpec = EgoSpec(), move_agents: bool = True) -> torch.Tensor:  # fmt: skip
    """(B,) mean squared penetration [m^2] per valid ego frame between the ego's box and each generated
    agent's box in the decoded x0_hat (B, A, T, D), both approximated by inscribed circles.

    Zero whenever no boxes overlap, so a logged (collision-free) future pays nothing; frames where the
    ego or the agent is invalid (valid (B, A, T)) and padded agents are left out. Every
    PENALTY_FRAME_STRIDE-th frame (an overlap lasts ~0.7 s in the samples that collide).
    ``move_agents=False`` stops the gradient through the agents: only the ego is pushed away.
    """
    poses = to_ego_frame(x0_hat, feats, cfg)[:, :, ::PENALTY_FRAME_STRIDE]  # (B, A, T', 3); ego row = rear axle
    valid = valid[:, :, ::PENALTY_FRAME_STRIDE]
    ego_pose = _ego_box_pose(poses[:, 0], ego)  # (B, T', 3)
    ego_size = torch.tensor([ego.length, ego.width], dtype=x0_hat.dtype, device=x0_hat.device).expand(
        x0_hat.shape[0], 2
    )
    ce, re = _box_circles(ego_pose, ego_size)  # (B, T, n, 2), (B, 1, 1)
    others = poses[:, 1:] if move_agents else poses[:, 1:].detach()
    ca, ra = _box_circles(others, feats.gen_sizes[:, 1:].to(x0_hat.dtype))  # (B, A-1, T, n, 2), (B, A-1, 1, 1)
    diff = ce[:, None, :, :, None, :] - ca[:, :, :, None, :, :]  # (B, A-1, T, n, n, 2)
    dist = torch.sqrt((diff**2).sum(-1) + 1e-6)
    pen = torch.relu(re[:, None, :, :, None] + ra[..., None] - dist) ** 2  # (B, A-1, T, n, n)
    w = valid[:, :1].float() * valid[:, 1:].float() * feats.gen_mask[:, 1:, None].float()  # (B, A-1, T)
    per_frame = (pen.sum((-1, -2)) * w).sum((1, 2))  # (B,)
    return per_frame / valid[:, 0].float().sum(-1).clamp_min(1.0)


def _lane_corridors(feats: Features, cfg: FeatureConfig, dtype) -> torch.Tensor:
    """(B, L * P, 7) per lane point: x, y, tangent cos, sin, left and right width, half the spacing to its
    neighbours [m]; padded segments get a far-away point with negative widths (never inside, never nearest)."""
    lanes = feats.lanes.to(dtype)  # (B, L, P, 6)
    B, L, P, _ = lanes.shape
    c = lanes[..., :2] * cfg.pos_scale  # (B, L, P, 2)
    step = torch.linalg.norm(c[:, :, 1:] - c[:, :, :-1], dim=-1)  # (B, L, P-1)
    half = 0.5 * torch.maximum(torch.cat([step[..., :1], step], -1), torch.cat([step, step[..., -1:]], -1))
    pad = ~feats.lanes_mask[:, :, None, None]
    c = torch.where(pad, torch.full_like(c, 1e4), c)
    widths = torch.where(pad, torch.full_like(lanes[..., 4:6], -1e4), lanes[..., 4:6] * cfg.size_scale)
    out = torch.cat([c, lanes[..., 2:4], widths, half[..., None]], -1)
    return out.reshape(B, L * P, 7)


def lane_distance(xy: torch.Tensor, feats: Features, cfg: FeatureConfig = FeatureConfig(),
                  near: torch.Tensor | None = None, corridors: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """(B, T) distance [m] of points xy (B, T, 2) (ego frame) outside every lane corridor of the features.

    A lane point's corridor is the rectangle along its tangent from its right to its left width and
    half the spacing to its neighbours back and forth; 0 inside any corridor of a valid lane segment.
    Differentiable in xy. ``near`` (B, T, K) restricts each point to K lane points (indices into L * P);
    ``corridors``: ``_lane_corridors`` of feats, when the caller already has them.
    """
    cor = _lane_corridors(feats, cfg, xy.dtype) if corridors is None else corridors  # (B, LP, 7)
    if near is None:
        cor = cor[:, None]  # (B, 1, LP, 7)
    else:
        B, T, K = near.shape
        cor = torch.gather(cor[:, None].expand(B, T, -1, 7), 2, near[..., None].expand(B, T, K, 7))  # (B, T, K, 7)
    e_lon, e_left, e_right = _corridor_excess(xy, cor)  # (B, T, LP or K) each
    out2 = e_lon**2 + e_left**2 + e_right**2
    return torch.sqrt(out2.min(-1).values.clamp_min(1e-12))  # (the clamp: no infinite gradient inside)


def _corridor_excess(xy: torch.Tensor, cor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """How far points xy (B, T, 2) lie outside each of corridors cor (B, T or 1, K, 7) [m]: along the
    tangent (signed: + ahead), beyond the left width and beyond the right width; each (B, T, K)."""
    d = xy[:, :, None, :] - cor[..., :2]  # (B, T, K, 2)
    tx, ty = cor[..., 2], cor[..., 3]
    lon = d[..., 0] * tx + d[..., 1] * ty
    lat = -d[..., 0] * ty + d[..., 1] * tx
    e_lon = torch.relu(lon.abs() - cor[..., 6]) * torch.sign(lon)
    return e_lon, torch.relu(lat - cor[..., 4]), torch.relu(-lat - cor[..., 5])


def _nearest_lane_points(xy: torch.Tensor, corridors: torch.Tensor, k: int, stride: int = 1) -> torch.Tensor:
    """(B, T, k) indices of the k lane points (of ``_lane_corridors``) nearest to xy (B, T, 2), searched on
    every ``stride``-th frame and shared by the frames after it (the ego moves < 1 m a frame, the
    corridors are ~2.8 m long)."""
    cor = corridors[..., :2]  # (B, LP, 2)
    q = xy[:, ::stride]  # (B, T', 2)
    d2 = (q**2).sum(-1, keepdim=True) + (cor**2).sum(-1)[:, None] - 2 * q @ cor.transpose(1, 2)  # (B, T', LP)
    idx = d2.topk(min(k, d2.shape[-1]), dim=-1, largest=False).indices
    return idx.repeat_interleave(stride, dim=1)[:, : xy.shape[1]]


def offroad_penalty(x0_hat: torch.Tensor, x0: torch.Tensor, feats: Features, valid: torch.Tensor,
                    cfg: FeatureConfig = FeatureConfig(), ego: EgoSpec = EgoSpec()) -> torch.Tensor:  # fmt: skip
    """(B,) mean squared excess [m^2] per valid ego frame of the ego box centre's distance outside the lane
    corridors (``lane_distance``) in x0_hat over the same distance in the logged x0.

    Relative to the log, so a logged future pays nothing even where the corridors miss some drivable
    area (intersections, lanes beyond the 48 nearest segments). Every PENALTY_FRAME_STRIDE-th frame.
    """
    sl = slice(None, None, PENALTY_FRAME_STRIDE)
    ego_hat = _ego_box_pose(to_ego_frame(x0_hat[:, :1], feats, cfg)[:, 0, sl], ego)  # (B, T', 3)
    cor = _lane_corridors(feats, cfg, x0_hat.dtype)  # (B, LP, 7), no gradient (features only)
    with torch.no_grad():  # only the corridors near the prediction: the full search costs ~15x with gradients
        ego_log = _ego_box_pose(to_ego_frame(x0[:, :1], feats, cfg)[:, 0, sl], ego)
        base = lane_distance(ego_log[..., :2], feats, cfg, _nearest_lane_points(ego_log[..., :2], cor, 16, 2), cor)
        near = _nearest_lane_points(ego_hat[..., :2], cor, OFFROAD_NEAREST_POINTS, 2)
    excess = torch.relu(lane_distance(ego_hat[..., :2], feats, cfg, near, cor) - base) ** 2  # (B, T')
    w = valid[:, 0, sl].float()
    return (excess * w).sum(-1) / w.sum(-1).clamp_min(1.0)


# ----------------------------------------------------------------------------- sampling-time guidance


GUIDANCE_MAX = 10.0  # the largest strength the planners and evaluate-model accept
GUIDANCE_NEAREST_POINTS = 16  # lane points searched per ego position for the off-road guard
GUIDANCE_PAIR_SLACK = 1.0  # [m] box pairs whose centres are this much beyond touching are left out


def _corridor_distance(xy: torch.Tensor, cor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance [m] of xy (S, T, 2) outside the nearest of its corridors cor (S, T, K, 7) (``_lane_corridors``
    rows), and its gradient in xy (S, T, 2) (0 inside a corridor)."""
    e_lon, e_left, e_right = _corridor_excess(xy, cor)  # (S, T, K) each
    e_lat = e_left - e_right
    out2 = e_lon**2 + e_left**2 + e_right**2  # (S, T, K)
    tx, ty = cor[..., 2], cor[..., 3]
    k = out2.argmin(-1, keepdim=True)

    def at(v):
        return torch.gather(v, -1, k)[..., 0]  # (S, T)

    dist = torch.sqrt(at(out2))
    gx, gy = at(tx), at(ty)
    el, ea = at(e_lon), at(e_lat)
    inv = torch.where(dist > 0, 1.0 / dist.clamp_min(1e-9), torch.zeros_like(dist))
    grad = torch.stack([(el * gx - ea * gy) * inv, (el * gy + ea * gx) * inv], -1)  # (el t + ea n) / d
    return dist, grad


@dataclass(frozen=True)
class GuidanceScene:
    """``Guidance.prepare``: one scene's constants, reused by every solver step."""

    num_frames: int
    along: torch.Tensor  # (1, A, 1, n, 1) circle offsets along each box's axis, in half-lengths
    radius: torch.Tensor  # (A,) circle radii incl. the margin (row 0: the ego)
    touch: torch.Tensor  # (A-1, 1) centre distance below which an ego-agent pair is looked at
    cos: torch.Tensor  # (1, A, 1) of each agent's heading at t = 0
    sin: torch.Tensor
    scale: torch.Tensor  # (T,) metres per model unit of the position channels
    corridors: torch.Tensor | None  # (1, LP, 7) lane corridors (None: no off-road guard)


@dataclass(frozen=True)
class Guidance:
    """Collision guidance of the solver's x0 estimates (a sampler option; off unless given).

    At every solver step whose signal share alpha(h) gives weight ``strength * alpha^alpha_power`` of at
    least ``min_weight``, the x0 estimate is decoded to boxes (ego and generated agents as 3 circles along
    their long axis, radius half the width + ``margin``) and moved ``iterations`` times by -weight x the
    gradient, in metres, of the energy sum over frames and circle pairs of penetration^2: overlapping ego
    and agent boxes are pushed apart, both of them. The off-road guard adds ``offroad`` x the squared
    excess of the ego box centre's distance outside the lane corridors over the unguided estimate's own
    to the energy from the second pass on (its step factor capped at 2, where a gradient step on a
    squared excess stops shrinking it) and runs one last pass alone, so a push does not take the ego
    further off the lanes than the model put it. Headings stay as the model predicted; frames in
    ``frozen`` (a known prefix of pivot / direct branches) do not move. The solver continues from the
    guided estimate, and the last step's estimate is the sample.
    """

    strength: float = 1.0
    offroad: float = 1.0  # weight of the ego's new off-road excess in the energy
    margin: float = 0.3  # [m] the inscribed circles leave a box's corners out
    iterations: int = 2
    alpha_power: float = 2.0  # the blurred high-noise estimates (means over modes) are left alone
    min_weight: float = 0.9  # with the defaults: the last two of 10 solver steps (alpha^2 0.97, 0.99)

    def __post_init__(self):
        for name in ("strength", "offroad", "margin", "alpha_power", "min_weight"):
            if not float(getattr(self, name)) >= 0.0:
                raise ValueError(f"guidance {name} must be >= 0, got {getattr(self, name)!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"guidance iterations must be an integer >= 1, got {self.iterations!r}")

    def weight(self, alpha: float) -> float:
        return float(self.strength) * float(alpha) ** float(self.alpha_power)

    @torch.no_grad()
    def prepare(self, feats: Features, num_frames: int, cfg: FeatureConfig = FeatureConfig(), ego: EgoSpec = EgoSpec(),
                dtype: torch.dtype = torch.float32) -> GuidanceScene:  # fmt: skip
        """What does not change across the solver steps of one scene (feats of batch 1)."""
        sizes = feats.gen_sizes[0].to(dtype).clone()  # (A, 2)
        sizes[0] = torch.tensor([ego.length, ego.width], dtype=dtype)
        half = (sizes[:, 0] - sizes[:, 1]).clamp_min(0.0) / 2  # (A,)
        radius = sizes.min(-1).values / 2 + float(self.margin)  # (A,)
        reach = half + radius  # (A,) centre to the far edge of the last circle
        psi = feats.gen_current[0, :, 2].to(dtype)[None, :, None]  # (1, A, 1) each agent's own frame at t = 0
        return GuidanceScene(
            num_frames=num_frames,
            along=torch.linspace(-1.0, 1.0, COLLISION_CIRCLES, dtype=dtype)[:, None] * half[None, :, None, None, None],
            radius=radius, touch=reach[0] + reach[1:, None] + GUIDANCE_PAIR_SLACK,
            cos=torch.cos(psi), sin=torch.sin(psi),
            scale=torch.as_tensor(position_scale(num_frames, cfg), dtype=dtype),
            corridors=_lane_corridors(feats, cfg, dtype) if float(self.offroad) > 0 else None,
        )  # fmt: skip

    @torch.no_grad()
    def __call__(self, x0: torch.Tensor, feats: Features, alpha: float, frozen: torch.Tensor | None = None,
                 cfg: FeatureConfig = FeatureConfig(), ego: EgoSpec = EgoSpec(),
                 scene: GuidanceScene | None = None) -> torch.Tensor:  # fmt: skip
        """x0 (S, A, T, D) model units of one scene (feats of batch 1) -> the guided estimate (new tensor,
        or x0 itself when this level's weight is below ``min_weight`` or no boxes overlap). frozen: (T,)
        bool; scene: ``prepare(feats, T, ...)``, to reuse across steps."""
        w = self.weight(alpha)
        if w < self.min_weight or self.strength <= 0:
            return x0
        S, A, T, _ = x0.shape
        dt = x0.dtype
        if scene is None or scene.num_frames != T or scene.radius.dtype != dt:
            scene = self.prepare(feats, T, cfg, ego, dt)
        poses = to_ego_frame(x0, feats, cfg)  # (S, A, T, 3); the ego row is its rear axle
        u = torch.stack([torch.cos(poses[..., 2]), torch.sin(poses[..., 2])], -1)  # (S, A, T, 2)
        pos = poses[..., :2].clone()
        pos[:, 0] += ego.rear_axle_to_center * u[:, 0]  # ego box centre
        offs = scene.along * u[..., None, :]  # (S, A, T, n, 2)
        radius = scene.radius
        gap = torch.linalg.norm(pos[:, 1:] - pos[:, :1], dim=-1)  # (S, A-1, T)
        close = (gap < scene.touch) & feats.gen_mask[0, 1:, None]

        def overlap_grad(pos, offs, close):
            """dE/dposition (R, A, T, 2) of the overlap energy over the close (sample, agent, frame) pairs."""
            s_i, a_i, t_i = close.nonzero(as_tuple=True)
            grad = torch.zeros_like(pos)
            if s_i.numel() == 0:
                return grad
            a_i = a_i + 1
            ce = pos[s_i, 0, t_i][:, None] + offs[s_i, 0, t_i]  # (M, n, 2)
            ca = pos[s_i, a_i, t_i][:, None] + offs[s_i, a_i, t_i]  # (M, n, 2)
            diff = ce[:, :, None] - ca[:, None]  # (M, n, n, 2)
            dist = torch.linalg.norm(diff, dim=-1).clamp_min(1e-6)
            pen = torch.relu(radius[0] + radius[a_i][:, None, None] - dist)  # (M, n, n)
            g = ((2.0 * pen / dist)[..., None] * diff).sum((1, 2))  # (M, 2) = -dE/d(ego centre)
            grad.index_put_((s_i, torch.zeros_like(a_i), t_i), -g, accumulate=True)
            grad.index_put_((s_i, a_i, t_i), g, accumulate=True)
            return grad

        grad = overlap_grad(pos, offs, close)
        rows = grad.flatten(1).abs().amax(1).nonzero()[:, 0]  # samples with an overlap: only they move
        if rows.numel() == 0:
            return x0
        pos, offs, close, grad = pos[rows], offs[rows], close[rows], grad[rows]
        free = None if frozen is None else (~frozen.reshape(-1)[:T]).to(dt)[None, :, None]  # (1, T, 1)
        off = float(self.offroad) > 0
        if off:  # only the frames where the ego moves can leave the lanes (no other frame ever moves)
            r_i, t_i = (grad[:, 0].abs().amax(-1) > 0).nonzero(as_tuple=True)
            cor = scene.corridors  # (1, LP, 7)
            near = _nearest_lane_points(pos[r_i, 0, t_i][None], cor, GUIDANCE_NEAREST_POINTS)  # (1, P, K)
            K = near.shape[-1]
            sel = torch.gather(cor[:, None].expand(1, near.shape[1], -1, 7), 2, near[..., None].expand(-1, -1, K, 7))
            base = _corridor_distance(pos[r_i, 0, t_i][None], sel)[0]  # (1, P)
        start = pos.clone()

        def guard(pos, step):
            """Add the off-road guard's step: the ego back towards its unguided distance from the lanes."""
            d, dd = _corridor_distance(pos[r_i, 0, t_i][None], sel)  # (1, P), (1, P, 2)
            f = min(2.0 * w * float(self.offroad), 2.0)  # a gradient step on excess^2: (1 - f) x excess remains
            step[r_i, 0, t_i] += f * (torch.relu(d - base)[..., None] * dd)[0]
            return step

        for it in range(self.iterations + int(off)):  # the collision passes, then one pass of the guard alone
            if it == 0:
                step = w * grad  # (R, A, T, 2) [m]; every off-road excess is 0 on the first pass
            else:
                step = w * overlap_grad(pos, offs, close) if it < self.iterations else torch.zeros_like(pos)
                if off:
                    step = guard(pos, step)
            if free is not None:
                step = step * free
            pos = pos - step
        delta = pos - start  # (R, A, T, 2) [m], ego frame
        c, s, sc = scene.cos, scene.sin, scene.scale  # into each agent's own frame; metres per model unit
        out = x0.clone()
        out[rows, ..., 0] += (c * delta[..., 0] + s * delta[..., 1]) / sc
        out[rows, ..., 1] += (-s * delta[..., 0] + c * delta[..., 1]) / sc
        return out
