"""A machine-speed yardstick: the public Diffusion Planner's network layout, with random weights.

Issue 4 sets the sampling-round target against "the public Diffusion Planner (6 M parameters, 107
context tokens) needs ~115 ms here for ONE sample end to end; its encoder alone is ~31 ms". The
machine those figures came from is not the one a later session runs on (the VMs differ by up to
~2.5x from day to day), so the benchmarks time this network in the same run as ours and report
each figure also as a ratio to it. Only the cost matters here, so this is an independent
re-implementation of the published layout (Zheng et al., ICLR 2025: MLP-Mixer agent and lane
encoders, a 3-layer fusion transformer over 32 agents + 5 static objects + 70 lanes, a 3-block DiT
decoder with self-attention over ego + 10 agents, cross-attention to the context and a route
encoder run inside every denoiser call; hidden 192, 6 heads; 10 DPM-Solver++ steps), not its code
or weights: 6.04 M parameters (``build().num_params()``); ``python bench/bench_reference.py`` times it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn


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
    generated: int = 11  # ego + 10 predicted neighbours
    future: int = 80
    steps: int = 10  # DPM-Solver++ model calls per sample

    @property
    def context_tokens(self) -> int:
        return self.agents + self.static + self.lanes


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class _Mixer(nn.Module):
    """MLP-Mixer block over (B, tokens, channels): token mixing, then channel mixing, pre-norm residuals."""

    def __init__(self, tokens: int, channels: int):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(channels), nn.LayerNorm(channels)
        self.tok, self.ch = _mlp(tokens, tokens, tokens), _mlp(channels, channels, channels)

    def forward(self, x):
        x = x + self.tok(self.n1(x).transpose(1, 2)).transpose(1, 2)
        return x + self.ch(self.n2(x))


class _PolylineEncoder(nn.Module):
    """(B, P, V, C) polylines or histories -> (B, P, hidden): channel and token pre-projections, mixers, mean."""

    def __init__(self, length: int, dim: int, hidden: int, depth: int, tokens: int = 64, channels: int = 128):
        super().__init__()
        self.ch_in, self.tok_in = _mlp(dim, channels, channels), _mlp(length, tokens, tokens)
        self.blocks = nn.ModuleList([_Mixer(tokens, channels) for _ in range(depth)])
        self.extra = nn.Linear(4, channels)  # type / traffic-light embedding
        self.norm = nn.LayerNorm(channels)
        self.out = _mlp(channels, hidden, hidden)

    def forward(self, x, extra):
        B, P, V, C = x.shape
        h = self.tok_in(self.ch_in(x.reshape(B * P, V, C)).transpose(1, 2)).transpose(1, 2)
        for blk in self.blocks:
            h = blk(h)
        h = h.mean(1) + self.extra(extra.reshape(B * P, -1))
        return self.out(self.norm(h)).view(B, P, -1)


class _Block(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp = _mlp(d, 4 * d, d)

    def forward(self, x):
        h = self.n1(x)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.mlp(self.n2(x))


class _DiTBlock(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.n = nn.ModuleList([nn.LayerNorm(d) for _ in range(4)])
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.cross = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp1, self.mlp2 = _mlp(d, 4 * d, d), _mlp(d, 4 * d, d)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))

    def forward(self, x, ctx, y):
        s1, c1, g1, s2, c2, g2 = (t.unsqueeze(1) for t in self.ada(y).chunk(6, -1))
        h = self.n[0](x) * (1 + c1) + s1
        x = x + g1 * self.attn(h, h, h, need_weights=False)[0]
        x = x + g2 * self.mlp1(self.n[1](x) * (1 + c2) + s2)
        x = self.cross(self.n[2](x), ctx, ctx, need_weights=False)[0]
        return self.mlp2(self.n[3](x))


class DiffusionPlannerLayout(nn.Module):
    """Encoder + DiT decoder in the published Diffusion Planner layout (random weights: a cost model)."""

    def __init__(self, cfg: RefConfig = RefConfig()):
        super().__init__()
        self.cfg, d = cfg, cfg.hidden
        self.agents = _PolylineEncoder(cfg.history, 9, d, cfg.depth)
        self.lanes = _PolylineEncoder(cfg.lane_points, 8, d, cfg.depth)
        self.static = _mlp(10, d, d)
        self.pos = nn.Linear(7, d)
        self.fusion = nn.ModuleList([_Block(d, cfg.heads) for _ in range(cfg.depth)])
        self.fusion_norm = nn.LayerNorm(d)
        out = (cfg.future + 1) * 4
        self.route = _PolylineEncoder(cfg.route_lanes * cfg.lane_points, 4, d, 1, tokens=32, channels=64)
        self.pre = _mlp(out, 512, d)
        self.agent_emb = nn.Parameter(torch.zeros(cfg.generated, d))
        self.t_mlp = nn.Sequential(nn.Linear(256, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList([_DiTBlock(d, cfg.heads) for _ in range(cfg.depth)])
        self.final_norm = nn.LayerNorm(d)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.final = nn.Sequential(
            nn.LayerNorm(d), nn.Linear(d, 4 * d), nn.GELU(), nn.LayerNorm(4 * d), nn.Linear(4 * d, out)
        )

    def inputs(self, batch: int = 1, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        c = self.cfg

        def r(*shape):
            return torch.randn(*shape, generator=generator)

        return {
            "agents": r(batch, c.agents, c.history, 9),
            "agent_types": r(batch, c.agents, 4),
            "lanes": r(batch, c.lanes, c.lane_points, 8),
            "lane_extra": r(batch, c.lanes, 4),
            "static": r(batch, c.static, 10),
            "pos": r(batch, c.context_tokens, 7),
            "route": r(batch, 1, c.route_lanes * c.lane_points, 4),
        }

    def encode(self, inp: dict[str, torch.Tensor]) -> torch.Tensor:
        x = torch.cat(
            [
                self.agents(inp["agents"], inp["agent_types"]),
                self.static(inp["static"]),
                self.lanes(inp["lanes"], inp["lane_extra"]),
            ],
            1,
        ) + self.pos(inp["pos"])  # (B, 107, d)
        for blk in self.fusion:
            x = blk(x)
        return self.fusion_norm(x)

    def denoise(self, x: torch.Tensor, h: torch.Tensor, ctx: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
        """x (B, P, 81, 4) -> x0 estimate (B, P, 81, 4); the route encoder runs in every call, as published."""
        B, P = x.shape[:2]
        half = 128
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        args = 1000.0 * h[:, None] * freqs[None]
        y = self.t_mlp(torch.cat([torch.cos(args), torch.sin(args)], -1))
        y = y + self.route(route, torch.zeros(B, 4)).view(B, -1)
        tok = self.pre(x.reshape(B, P, -1)) + self.agent_emb
        for blk in self.blocks:
            tok = blk(tok, ctx, y)
        shift, scale = self.final_ada(y).chunk(2, -1)
        tok = self.final_norm(tok) * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)
        return self.final(tok).view(B, P, -1, 4)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())


def build(seed: int = 0) -> DiffusionPlannerLayout:
    torch.manual_seed(seed)
    return DiffusionPlannerLayout().eval()


@torch.inference_mode()
def one_sample(model: DiffusionPlannerLayout, inp: dict[str, torch.Tensor], generator: torch.Generator | None = None):
    """One planning sample end to end: encode, then ``steps`` DPM-Solver++(2M) denoiser calls (our solver,
    whose cost is the model's); the current state is re-imposed after every step, as published."""
    from core.diffusion import VPSchedule
    from core.sampler import sample_dpmpp_2m, time_grid

    c, sched = model.cfg, VPSchedule()
    ctx = model.encode(inp)
    x = torch.randn(1, c.generated, c.future + 1, 4, generator=generator)
    now = x[:, :, :1].clone()

    def correct(xt, alpha, sigma, generator=None):
        xt = xt.clone()
        xt[:, :, :1] = now
        return xt

    def denoise(xt, h):
        return model.denoise(xt, h, ctx, inp["route"])

    return sample_dpmpp_2m(denoise, x, time_grid(sched, c.steps), sched, correct, generator)


def self_check() -> None:
    """The layout's published size, and a sample that keeps the current state (was tests/test_bench_reference.py;
    tests do not import bench/)."""
    model = build()
    assert 5.8e6 < model.num_params() < 6.3e6, model.num_params()  # "6 M parameters" (issue 4)
    assert model.cfg.context_tokens == 107
    inp = model.inputs(1, torch.Generator().manual_seed(0))
    assert model.encode(inp).shape == (1, 107, 192)
    x = torch.randn(1, 11, 81, 4, generator=torch.Generator().manual_seed(1))
    out = one_sample(model, inp, torch.Generator().manual_seed(1))
    assert out.shape == (1, 11, 81, 4) and torch.isfinite(out).all()
    torch.testing.assert_close(out[:, :, 0], x[:, :, 0])  # frame 0 (now) is re-imposed after every step
    assert not torch.allclose(out[:, :, 1:], x[:, :, 1:])
    print(f"dp_reference: {model.num_params() / 1e6:.2f} M parameters, {model.cfg.context_tokens} context tokens: ok")


if __name__ == "__main__":
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    self_check()
