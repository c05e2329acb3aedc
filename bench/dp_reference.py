"""A same-run yardstick: the public Diffusion Planner's network, rebuilt for its cost, with random weights.

Our speed figures are ratios to one sample of this network timed in the same process, because the
machines and their loads differ from day to day and one scale factor does not carry across thread
counts (issue 38). Only the cost matters, so this is an independent re-implementation of the published
layout (Zheng et al., ICLR 2025; the public code's default config), not its code or weights:

- encoder: MLP-Mixer encoders of the valid agents (21 history frames, 3 mixer blocks) and valid lanes
  (20 points, 3 blocks), an MLP of the valid static objects, a position embedding, a 3-layer fusion
  transformer over the 32 + 5 + 70 = 107 slots with a key padding mask (query normed, keys and values
  not, as published);
- decoder: a 3-block DiT over ego + 10 predicted agents (self-attention with the agents' padding mask,
  gated MLP, cross-attention to all 107 context tokens, MLP), whose route encoder (a 1-block mixer
  over 25 x 20 route points) runs inside every network evaluation, as published;
- the cost-relevant details of the public code: ``nn.MultiheadAttention`` with its attention weights
  computed (``need_weights`` left at its default, so no fused kernel), the tanh GELU in the DiT and its
  final layer, the exact GELU in the encoders, hidden 192, 6 heads;
- sampling: DPM-Solver++(2M) multistep, 10 steps on a log-SNR grid from t = 1 to 1e-3, then
  ``denoise_to_zero``: 11 network evaluations (``RefConfig.evaluations``), the current state
  re-imposed after every step.

6.04 M parameters (``build().num_params()``). ``Occupancy`` sets how many agent, static, lane and route
slots are valid: the encoders skip padded ones, as published, so a sample's cost depends on the scene.
``python bench/bench_reference.py`` times it against our tick; ``python bench/dp_reference.py`` checks it
(``self_check``: size, the cost-relevant forms, 11 evaluations, the skipped slots).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: the repository's core

from core.diffusion import VPSchedule  # noqa: E402
from core.sampler import sample_dpmpp_2m, time_grid  # noqa: E402


@dataclass(frozen=True)
class RefConfig:
    hidden: int = 192
    heads: int = 6
    depth: int = 3  # mixer blocks per encoder, fusion layers, DiT blocks
    agents: int = 32  # context agents, 21 history frames
    history: int = 21
    static: int = 5
    lanes: int = 70
    lane_points: int = 20
    route_lanes: int = 25
    predicted: int = 10  # predicted neighbours; the decoder generates ego + these
    future: int = 80
    steps: int = 10  # DPM-Solver++ steps; denoise_to_zero adds one evaluation

    @property
    def generated(self) -> int:
        return 1 + self.predicted

    @property
    def context_tokens(self) -> int:
        return self.agents + self.static + self.lanes

    @property
    def evaluations(self) -> int:
        """Network evaluations per sample: one per solver step (multistep) + the final denoise_to_zero."""
        return self.steps + 1


@dataclass(frozen=True)
class Occupancy:
    """Valid slots of one scene (the rest are zero padding, which the encoders skip)."""

    agents: int
    static: int
    lanes: int
    route_lanes: int

    @classmethod
    def full(cls, cfg: RefConfig = RefConfig()) -> Occupancy:
        return cls(cfg.agents, cfg.static, cfg.lanes, cfg.route_lanes)


def _mlp(d_in: int, d_hidden: int, d_out: int, tanh: bool = False) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, d_hidden), nn.GELU(approximate="tanh" if tanh else "none"), nn.Linear(d_hidden, d_out)
    )


class _Mixer(nn.Module):
    """MLP-Mixer block over (n, tokens, channels): token mixing, then channel mixing, pre-norm residuals."""

    def __init__(self, tokens: int, channels: int):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(channels), nn.LayerNorm(channels)
        self.tok, self.ch = _mlp(tokens, tokens, tokens), _mlp(channels, channels, channels)

    def forward(self, x):
        x = x + self.tok(self.n1(x).transpose(1, 2)).transpose(1, 2)
        return x + self.ch(self.n2(x))


class _MixerEncoder(nn.Module):
    """(n, V, C) polylines or histories -> (n, hidden): channel and token pre-projections, mixers, mean pool,
    an additive per-row embedding, norm, output MLP."""

    def __init__(self, length: int, dim: int, hidden: int, depth: int, tokens: int = 64, channels: int = 128):
        super().__init__()
        self.ch_in, self.tok_in = _mlp(dim, channels, channels), _mlp(length, tokens, tokens)
        self.blocks = nn.ModuleList([_Mixer(tokens, channels) for _ in range(depth)])
        self.norm = nn.LayerNorm(channels)
        self.out = _mlp(channels, hidden, hidden)

    def forward(self, x, extra=None):
        h = self.tok_in(self.ch_in(x).transpose(1, 2)).transpose(1, 2)  # (n, tokens, channels)
        for blk in self.blocks:
            h = blk(h)
        h = h.mean(1)
        return self.out(self.norm(h if extra is None else h + extra))


def _padding(x: torch.Tensor) -> torch.Tensor:
    """Slots whose every value is zero (the public code's validity test), over all dims after the first two."""
    return ~(x != 0).flatten(2).any(-1)


def _encode_valid(fn, x: torch.Tensor, pad: torch.Tensor, width: int, *extra) -> torch.Tensor:
    """fn on the valid slots of x (B, P, ...) only, scattered back into zeros (B, P, width)."""
    B, P = pad.shape
    keep = ~pad.reshape(-1)
    out = x.new_zeros(B * P, width)
    if bool(keep.any()):
        out[keep] = fn(x.reshape(B * P, *x.shape[2:])[keep], *(e.reshape(B * P, *e.shape[2:])[keep] for e in extra))
    return out.view(B, P, width)


class _FusionBlock(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp = _mlp(d, 4 * d, d)

    def forward(self, x, pad):
        x = x + self.attn(self.n1(x), x, x, key_padding_mask=pad)[0]  # weights computed, as published
        return x + self.mlp(self.n2(x))


class _DiTBlock(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.n = nn.ModuleList([nn.LayerNorm(d) for _ in range(4)])
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.cross = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp1, self.mlp2 = _mlp(d, 4 * d, d, tanh=True), _mlp(d, 4 * d, d, tanh=True)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))

    def forward(self, x, ctx, y, pad):
        s1, c1, g1, s2, c2, g2 = (t.unsqueeze(1) for t in self.ada(y).chunk(6, -1))
        h = self.n[0](x) * (1 + c1) + s1
        x = x + g1 * self.attn(h, h, h, key_padding_mask=pad)[0]
        x = x + g2 * self.mlp1(self.n[1](x) * (1 + c2) + s2)
        x = self.cross(self.n[2](x), ctx, ctx)[0]
        return self.mlp2(self.n[3](x))


class DiffusionPlannerLayout(nn.Module):
    """Encoder + DiT decoder in the published Diffusion Planner layout (random weights: a cost model)."""

    def __init__(self, cfg: RefConfig = RefConfig()):
        super().__init__()
        self.cfg, d = cfg, cfg.hidden
        self.agents = _MixerEncoder(cfg.history, 8 + 1, d, cfg.depth)  # 8 state channels + a validity flag
        self.agent_type = nn.Linear(3, 128)
        self.lanes = _MixerEncoder(cfg.lane_points, 8, d, cfg.depth)
        self.speed_limit, self.traffic = nn.Linear(1, 128), nn.Linear(4, 128)
        self.unknown_speed = nn.Parameter(torch.zeros(128))
        self.static = _mlp(10, d, d)
        self.pos = nn.Linear(7, d)
        self.fusion = nn.ModuleList([_FusionBlock(d, cfg.heads) for _ in range(cfg.depth)])
        self.fusion_norm = nn.LayerNorm(d)
        out = (cfg.future + 1) * 4
        self.route = _MixerEncoder(cfg.route_lanes * cfg.lane_points, 4, d, 1, tokens=32, channels=64)
        self.pre = _mlp(out, 512, d)
        self.agent_emb = nn.Parameter(torch.zeros(2, d))  # ego, neighbour
        self.t_mlp = nn.Sequential(nn.Linear(256, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList([_DiTBlock(d, cfg.heads) for _ in range(cfg.depth)])
        self.final_norm = nn.LayerNorm(d)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.final = nn.Sequential(
            nn.LayerNorm(d),
            nn.Linear(d, 4 * d),
            nn.GELU(approximate="tanh"),
            nn.LayerNorm(4 * d),
            nn.Linear(4 * d, out),
        )

    def inputs(
        self, batch: int = 1, generator: torch.Generator | None = None, occupancy: Occupancy | None = None
    ) -> dict[str, torch.Tensor]:
        """Random inputs with ``occupancy`` valid slots of each kind (default: all), zeros in the rest."""
        c = self.cfg
        occ = occupancy or Occupancy.full(c)

        def r(n_valid, *shape):
            x = torch.randn(batch, *shape, generator=generator)
            x[:, n_valid:] = 0.0
            return x

        lanes = r(occ.lanes, c.lanes, c.lane_points, 12)  # 8 geometry channels + 4 traffic-light channels
        return {
            "agents": r(occ.agents, c.agents, c.history, 11),  # 8 state channels + 3 type channels
            "ego": torch.randn(batch, 4, generator=generator),
            "lanes": lanes,
            "speed_limit": r(occ.lanes, c.lanes, 1),
            "has_speed_limit": torch.rand(batch, c.lanes, 1, generator=generator) < 0.5,
            "static": r(occ.static, c.static, 10),
            "route": r(occ.route_lanes, c.route_lanes, c.lane_points, 4),
        }

    def encode(self, inp: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, 107, d) context tokens; padded slots are skipped by the encoders and masked in the fusion."""
        agents, lanes, static = inp["agents"], inp["lanes"], inp["static"]
        state = agents[..., :8]
        flag = (state != 0).any(-1, keepdim=True).float()  # (B, P, V, 1) which history frames exist
        a_pad, l_pad, s_pad = _padding(state), _padding(lanes[..., :8]), _padding(static)

        def agent_fn(x, types):
            return self.agents(x, self.agent_type(types))

        def lane_fn(x, limit, has):
            speed = torch.where(has, self.speed_limit(limit), self.unknown_speed)
            return self.lanes(x[..., :8], speed + self.traffic(x[:, 0, 8:]))

        d = self.cfg.hidden
        tok = torch.cat(
            [
                _encode_valid(agent_fn, torch.cat([state, flag], -1), a_pad, d, agents[:, :, -1, 8:]),
                _encode_valid(self.static, static, s_pad, d),
                _encode_valid(lane_fn, lanes, l_pad, d, inp["speed_limit"], inp["has_speed_limit"]),
            ],
            1,
        )  # (B, 107, d)
        pos = torch.cat(
            [agents[:, :, -1, :7], static[..., :7], lanes[:, :, self.cfg.lane_points // 2, :7]], 1
        )  # (B, 107, 7) the public code's x, y, heading, type one-hot
        pad = torch.cat([a_pad, s_pad, l_pad], 1)
        tok = tok + _encode_valid(self.pos, pos, pad, d)
        pad[:, 0] = False  # the ego's slot is never masked
        for blk in self.fusion:
            tok = blk(tok, pad)
        return self.fusion_norm(tok)

    def route_encoding(self, route: torch.Tensor) -> torch.Tensor:
        """(B, 25, 20, 4) route lanes -> (B, d): the mixer over all route points of the scenes with a route."""
        B = route.shape[0]
        flat = route.reshape(B, 1, -1, 4)  # all route points as one sequence
        return _encode_valid(self.route, flat, _padding(flat), self.cfg.hidden).view(B, -1)

    def denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: torch.Tensor, route: torch.Tensor, pad: torch.Tensor):
        """x (B, P, 81 * 4), t (B,) -> x0 estimate (B, P, 81 * 4); the route encoder runs in every call."""
        B, P, _ = x.shape
        half = 128
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=x.device) / half)
        args = t[:, None].float() * freqs[None]
        y = self.route_encoding(route) + self.t_mlp(torch.cat([torch.cos(args), torch.sin(args)], -1))
        emb = torch.cat([self.agent_emb[:1], self.agent_emb[1:].expand(P - 1, -1)])  # (P, d)
        tok = self.pre(x) + emb
        for blk in self.blocks:
            tok = blk(tok, ctx, y, pad)
        shift, scale = self.final_ada(y).chunk(2, -1)
        tok = self.final_norm(tok) * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)
        return self.final(tok)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


def build(seed: int = 0) -> DiffusionPlannerLayout:
    torch.manual_seed(seed)
    return DiffusionPlannerLayout().eval()


@torch.inference_mode()
def one_sample(model: DiffusionPlannerLayout, inp: dict[str, torch.Tensor], generator: torch.Generator | None = None):
    """One planning sample end to end (B, 11, 81, 4): encode, then ``cfg.evaluations`` denoiser calls, the
    current states (frame 0) re-imposed after every step. Our DPM-Solver++(2M) on ``steps + 1`` log-SNR
    times down to 1e-3 is the public solver's multistep order 2 with denoise_to_zero: ``steps`` updates
    (first order first) between those times, then the last evaluation's x0 is the sample."""
    c, sched = model.cfg, VPSchedule()
    ctx = model.encode(inp)
    B, P = inp["agents"].shape[0], c.generated
    now = torch.cat([inp["ego"][:, None], inp["agents"][:, : c.predicted, -1, :4]], 1)  # (B, P, 4)
    device = inp["ego"].device  # the model's device (bench/bench_gpu.py runs it on a GPU)
    pad = torch.cat(
        [torch.zeros(B, 1, dtype=torch.bool, device=device), _padding(inp["agents"][:, : c.predicted, -1:, :4])], 1
    )
    noise = 0.5 * torch.randn(B, P, c.future, 4, generator=generator, device=device)
    x = torch.cat([now[:, :, None], noise], 2)  # (B, P, 81, 4)

    def correct(xt, alpha, sigma, generator=None):
        xt = xt.clone()
        xt[:, :, 0] = now
        return xt

    def denoise(xt, t):
        return model.denoise(xt.reshape(B, P, -1), t, ctx, inp["route"], pad).view(B, P, -1, 4)

    times = time_grid(sched, c.evaluations, 1.0, 1e-3)
    return sample_dpmpp_2m(denoise, x, times, sched, correct, generator)


def _counting(module: nn.Module, counts: list[int]):
    """Forward hook: the number of rows each call of ``module`` sees."""
    return module.register_forward_hook(lambda m, args, out: counts.append(args[0].shape[0]))


def self_check() -> None:
    """The public default config's size and cost structure (tests do not import bench/)."""
    model = build()
    assert 6.03e6 < model.num_params() < 6.05e6, model.num_params()  # the public default config: 6.04 M
    assert model.cfg.context_tokens == 107 and model.cfg.evaluations == 11  # 10 steps + denoise_to_zero
    # the public code's forms: tanh GELU in the DiT, exact in the encoders; attention weights computed
    assert model.blocks[0].mlp1[1].approximate == "tanh" and model.final[2].approximate == "tanh"
    assert model.agents.ch_in[1].approximate == "none" and model.pre[1].approximate == "none"
    assert isinstance(model.blocks[0].attn, nn.MultiheadAttention)

    inp = model.inputs(1, torch.Generator().manual_seed(0))
    assert model.encode(inp).shape == (1, 107, 192)
    calls, route_rows = [], []
    denoise = model.denoise
    model.denoise = lambda *a: calls.append(float(a[1][0])) or denoise(*a)
    hook = _counting(model.route, route_rows)
    out = one_sample(model, inp, torch.Generator().manual_seed(1))
    hook.remove()
    del model.denoise
    assert len(calls) == 11 and route_rows == [1] * 11, (calls, route_rows)  # the route encoder in every call
    assert calls[0] == 1.0 and abs(calls[-1] - 1e-3) < 1e-9  # t = 1 down to the public solver's t_end
    assert out.shape == (1, 11, 81, 4) and torch.isfinite(out).all()
    now = torch.cat([inp["ego"][:, None], inp["agents"][:, :10, -1, :4]], 1)
    torch.testing.assert_close(out[:, :, 0], now, rtol=0, atol=0)  # frame 0 re-imposed after every step

    occ = Occupancy(agents=9, static=0, lanes=28, route_lanes=4)
    rows: dict[str, list[int]] = {"agents": [], "lanes": [], "static": []}
    hooks = [_counting(getattr(model, k), v) for k, v in rows.items()]
    tokens = model.encode(model.inputs(1, torch.Generator().manual_seed(0), occ))
    for h in hooks:
        h.remove()
    assert rows == {"agents": [9], "lanes": [28], "static": []}, rows  # padded slots skipped
    assert torch.isfinite(tokens).all()
    print(f"dp_reference: {model.num_params() / 1e6:.2f} M parameters, {model.cfg.evaluations} evaluations: ok")


if __name__ == "__main__":
    self_check()
