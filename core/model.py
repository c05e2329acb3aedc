"""Context encoder + DiT denoiser over agent trajectory tokens (G_shared and G_full are two instances).

One token per generated agent (its whole future flattened -> linear embedding, plus the agent's
encoded history token), self-attention across agents, gated cross-attention to the context tokens
(agent histories, lane segments, route), adaLN-Zero on a sinusoidal diffusion-time embedding and a
zero-initialised output layer (DiT, Peebles & Xie). ``G_full`` additionally reads a known-frames
mask and the clean known values (pivot conditioning, paper Sec. III-C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .diffusion import VPSchedule
from .features import (
    AGENT_ATTR_DIM,
    AGENT_FRAME_DIM,
    BOTTLENECK_DIM,
    DERIVED_AGENT_DIM,
    LANE_ATTR_DIM,
    LANE_POINT_DIM,
    ROUTE_POINT_DIM,
    STOP_LINE_DIM,
    FeatureConfig,
    Features,
    bottleneck_features,
    derived_agent_features,
    stop_line_features,
)


@dataclass(frozen=True)
class ModelConfig:
    horizon: int = 80  # T frames generated (G_shared: 60 = 6 s, the longest pivot)
    conditional: bool = True  # reads known-frames mask + clean values (G_full)
    d_model: int = 128
    heads: int = 4
    encoder_layers: int = 1
    dit_blocks: int = 2
    mlp_ratio: float = 2.0
    derived_agent_features: bool = True  # append features.derived_agent_features to each agent token
    stop_line_features: bool = True  # append features.stop_line_features to each agent token
    # append features.bottleneck_features (off in every shipped generator so far; train --bottleneck-features)
    bottleneck_features: bool = False
    features: FeatureConfig = FeatureConfig()


MODEL_CONFIGS = {
    "G_shared": ModelConfig(horizon=60, conditional=False, encoder_layers=2),
    "G_full": ModelConfig(horizon=80, conditional=True, encoder_layers=2),
}


def modulate(x: torch.Tensor, shift: torch.Tensor, scale1: torch.Tensor) -> torch.Tensor:
    """adaLN: x (B, A, C) * (1 + scale) + shift, with shift and scale1 = 1 + scale as (B or 1, 1, C)."""
    return torch.addcmul(shift, x, scale1)


def _as_modulation(chunks: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    """adaLN chunks (B, C) in (shift, scale, gate) triples -> (B, 1, C) with 1 + scale (what ``modulate`` and
    the gated residuals read), computed once per diffusion time instead of once per use."""
    out = []
    for i, x in enumerate(chunks):
        out.append((x + 1.0 if i % 3 == 1 else x).unsqueeze(1))
    return tuple(out)


# Inference-only shortcuts (issue 38): the tanh GELU as a sigmoid, all-valid attention masks dropped, the agent
# cues derived once for both encoders, G_full's known frames projected once a stage (``known_embedding``). Each
# gives the plain path's values to float rounding or bitwise (tests/test_inference_path.py); False runs the plain
# path (the tests' reference, A/B timing in bench/bench_inference.py).
FAST_INFERENCE = True

_GELU_K = 2.0 * math.sqrt(2.0 / math.pi)


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    """GELU's tanh form without autograd: 0.5 x (1 + tanh(u)) = x sigmoid(2u), u = sqrt(2 / pi) (x + 0.044715 x^3).
    The same function to float rounding (~3e-7 from float64, as F.gelu's), ~1.2-2x faster here: this CPU build's
    tanh kernel is ~3x slower than its sigmoid."""
    u = torch.addcmul(x, x * x, x, value=0.044715).mul_(_GELU_K)
    return x * u.sigmoid_()


class Mlp(nn.Module):
    def __init__(self, d_in: int, d_hidden: int, d_out: int):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(d_in, d_hidden), nn.Linear(d_hidden, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.fc1(x)
        if not FAST_INFERENCE or torch.is_grad_enabled() or h.dtype != torch.float32:  # training: F.gelu
            return self.fc2(F.gelu(h, approximate="tanh"))
        return self.fc2(gelu_tanh(h))


class TimestepEmbedder(nn.Module):
    """Sinusoidal embedding of the diffusion time h in [0, 1] (scaled to [0, 1000]) -> MLP."""

    def __init__(self, d: int, freq_dim: int = 128):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d), nn.SiLU(), nn.Linear(d, d))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=h.device, dtype=torch.float32) / half)
        args = 1000.0 * h.float()[:, None] * freqs[None]  # (B, half)
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], -1))  # (B, d)


class Attention(nn.Module):
    """Multi-head attention; keys/values may be precomputed (``kv``) for cross-attention caching."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)

    def project_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, N, C = ctx.shape
        kv = self.kv(ctx).view(B, N, 2, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)  # (2, B, h, N, c)
        k, v = kv.unbind(0)  # not kv[0], kv[1]: each index's backward zero-fills a full (2, B, h, N, c) buffer
        return k, v

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor) -> torch.Tensor:
        """x (B, Q, C); kv (Bc, h, N, c) with Bc = B or 1 (shared context); mask (Bc, N) bool or None (all valid)."""
        B, Q, C = x.shape
        k, v = kv
        Bc = k.shape[0]
        q = self.q(x).view(B, Q, self.heads, C // self.heads).transpose(1, 2)  # (B, h, Q, c)
        if Bc == 1 and B > 1:  # one context for all samples: fold the samples into the queries
            q = q.transpose(0, 1).reshape(1, self.heads, B * Q, C // self.heads)  # (1, h, B*Q, c)
        m = None if mask is None else mask[:, None, None, :]  # None: every key valid (the same values, faster)
        if q.dtype == torch.bfloat16 and q.device.type == "cpu":
            # bf16 autocast (train --precision bf16): the CPU's bf16 attention backward is ~2x slower than fp32's
            with torch.autocast("cpu", enabled=False):
                y = F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=m)
        else:
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=m)  # (Bc, h, Q', c)
        if Bc == 1 and B > 1:
            y = y.reshape(self.heads, B, Q, C // self.heads).transpose(0, 1)  # (B, h, Q, c)
        return self.out(y.transpose(1, 2).reshape(B, Q, C))  # (B, Q, C)


class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = Attention(d, heads)
        self.mlp = Mlp(d, int(d * mlp_ratio), d)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)  # (B, N, C)
        x = x + self.attn(h, self.attn.project_kv(h), mask)  # (B, N, C)
        return x + self.mlp(self.norm2(x))  # (B, N, C)


@dataclass(frozen=True)
class EncodedContext:
    """Encoder output reused by every denoising step: tokens (Bc, N, C), mask (Bc, N),
    agent_tokens (Bc, A, C) (the generated agents' history tokens, projected),
    kv: per DiT block the cross-attention keys and values (Bc, heads, N, c)."""

    tokens: torch.Tensor
    mask: torch.Tensor
    agent_tokens: torch.Tensor
    kv: tuple[tuple[torch.Tensor, torch.Tensor], ...]


class ContextEncoder(nn.Module):
    """Agents-history, lane and route tokens -> a few transformer layers -> context tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        f, d = cfg.features, cfg.d_model
        self.derived = cfg.derived_agent_features
        self.stop_lines = cfg.stop_line_features
        self.bottleneck = cfg.bottleneck_features
        d_agent = f.history_frames * AGENT_FRAME_DIM + AGENT_ATTR_DIM
        d_agent += (DERIVED_AGENT_DIM if self.derived else 0) + (STOP_LINE_DIM if self.stop_lines else 0)
        d_agent += BOTTLENECK_DIM if self.bottleneck else 0
        self.agent_in = Mlp(d_agent, d, d)
        self.lane_in = Mlp(f.lane_points * LANE_POINT_DIM + LANE_ATTR_DIM, d, d)
        self.route_in = Mlp(f.route_points * ROUTE_POINT_DIM, d, d)
        self.cfg_features = f
        self.kind = nn.Parameter(torch.zeros(3, d))
        self.layers = nn.ModuleList([EncoderLayer(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.encoder_layers)])
        self.norm = nn.LayerNorm(d)

    # Batches of at least 2 x CHUNK_ROWS scenes (training's) are encoded in chunks of this many scenes,
    # sorted by their token count, each chunk cut to its own fullest scene: a random batch of 128 clips
    # carries ~33 valid tokens a scene but pays for its fullest one's ~62 when encoded whole. The valid
    # tokens, and so every output and gradient the models use, are the same either way (to float
    # rounding); only the padding slots differ (zeros here). 0 = always encode the batch whole.
    CHUNK_ROWS = 32

    def forward(self, feats: Features, memo: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, Na + L + R, C), mask (B, Na + L + R), with Na >= A and L >= 1 the batch's largest
        valid agent and lane counts (valid tokens come first in every slot group, so the trailing
        all-padding slots of the batch are cut: exactly the same result, far fewer tokens)."""
        (_, na, nl), *chunks = self.chunk_plan(feats)
        if not chunks:
            return self._encode(feats, na, nl, memo)
        parts = []
        for idx, ca, cl in chunks:
            x, _ = self._encode(feats.select(idx), ca, cl)  # (b, ca + cl + R, C)
            b, C = x.shape[0], x.shape[2]
            pad_a, pad_l = x.new_zeros(b, na - ca, C), x.new_zeros(b, nl - cl, C)
            parts.append(torch.cat([x[:, :ca], pad_a, x[:, ca : ca + cl], pad_l, x[:, ca + cl :]], 1))  # (b, N, C)
        order = torch.cat([idx for idx, _, _ in chunks])  # (B,) the rows in chunk order
        tokens = torch.cat(parts)[torch.argsort(order)]  # (B, na + nl + R, C), back in batch order
        return tokens, self._mask(feats, na, nl)

    def chunk_plan(self, feats: Features) -> list[tuple[torch.Tensor, int, int]]:
        """What ``forward`` encodes: first (all rows, Na, L) of the whole batch, then, for a batch of at least
        2 x CHUNK_ROWS, each chunk as (its rows (b,), its Na, its L), the rows sorted by token count."""
        A = feats.gen_mask.shape[1]
        n_agents = feats.agents_mask.sum(1).clamp(min=A)  # (B,)
        n_lanes = feats.lanes_mask.sum(1).clamp(min=1)  # (B,)
        plan = [(torch.arange(feats.batch_size), int(n_agents.max()), int(n_lanes.max()))]
        rows = self.CHUNK_ROWS
        if rows <= 0 or feats.batch_size < 2 * rows:
            return plan
        order = torch.argsort(n_agents + n_lanes, stable=True)  # (B,) fewest tokens first
        return plan + [(idx, int(n_agents[idx].max()), int(n_lanes[idx].max())) for idx in order.split(rows)]

    @staticmethod
    def _mask(feats: Features, na: int, nl: int) -> torch.Tensor:
        mask = torch.cat([feats.agents_mask[:, :na], feats.lanes_mask[:, :nl], feats.route_mask], 1)  # (B, N)
        mask[:, 0] = True  # the ego token always exists (no row attends to nothing)
        return mask

    def _encode(self, feats: Features, na: int, nl: int, memo: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoder on the first ``na`` agent and ``nl`` lane slots of every scene of ``feats``. ``memo``: a
        dict shared by the encoders of one scene, so that G_shared and G_full derive the agent cues once."""
        a, la, ro, mask = self.inputs(feats, na, nl, memo)
        return self.network(a, la, ro, mask), mask.view(feats.batch_size, -1)  # (B, N, C), (B, N)

    def inputs(self, feats: Features, na: int, nl: int, memo: dict | None = None) -> tuple[torch.Tensor, ...]:
        """The network's inputs: agent tokens' features (B, Na, d_agent), lanes' (B, L, d_lane), route's (B, R,
        d_route) and the token mask (B, N) (``_encode``)."""
        memo = {} if memo is None or not FAST_INFERENCE else memo

        def cue(fn):
            key = (fn.__name__, na, self.cfg_features)
            if key not in memo:
                memo[key] = fn(feats, self.cfg_features, na)
            return memo[key]

        a = [feats.agents[:, :na].flatten(2), feats.agents_attr[:, :na]]  # (B, Na, H*7), (B, Na, 7)
        if self.derived:
            a.append(cue(derived_agent_features))  # (B, Na, 9)
        if self.stop_lines:
            a.append(cue(stop_line_features))  # (B, Na, 7)
        if self.bottleneck:
            a.append(cue(bottleneck_features))  # (B, Na, 6)
        a = torch.cat(a, -1)  # (B, Na, H*7 + 7 [+ 9] [+ 7] [+ 6])
        la = torch.cat([feats.lanes[:, :nl].flatten(2), feats.lanes_attr[:, :nl]], -1)  # (B, L, P*6 + 9)
        ro = feats.route.flatten(2)  # (B, R, P*4)
        return a, la, ro, self._mask(feats, na, nl)

    def network(self, a: torch.Tensor, la: torch.Tensor, ro: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Context tokens (B, N, C) from ``inputs``."""
        x = torch.cat(
            [self.agent_in(a) + self.kind[0], self.lane_in(la) + self.kind[1], self.route_in(ro) + self.kind[2]], 1
        )  # (B, N, C)
        for layer in self.layers:
            x = layer(x, mask)  # (B, N, C)
        return self.norm(x)  # (B, N, C)


class DiTBlock(nn.Module):
    """adaLN-Zero block: self-attention across agents, gated cross-attention to context, MLP."""

    def __init__(self, d: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.norm3 = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.attn, self.cross = Attention(d, heads), Attention(d, heads)
        self.mlp = Mlp(d, int(d * mlp_ratio), d)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 9 * d))

    def forward(self, x, mod, agent_mask, kv, ctx_mask):
        """x (B, A, C), mod the 9 adaLN chunks of ``self.ada(c)`` as ``_as_modulation`` gives them,
        agent_mask (B or 1, A), kv cached context (Bc, h, N, c)."""
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = mod  # 9 x (B or 1, 1, C): shift, 1 + scale, gate
        h = modulate(self.norm1(x), s1, b1)  # (B, A, C)
        x = torch.addcmul(x, g1, self.attn(h, self.attn.project_kv(h), agent_mask))  # (B, A, C)
        x = torch.addcmul(x, g2, self.cross(modulate(self.norm2(x), s2, b2), kv, ctx_mask))  # (B, A, C)
        return torch.addcmul(x, g3, self.mlp(modulate(self.norm3(x), s3, b3)))  # (B, A, C)


class FinalLayer(nn.Module):
    def __init__(self, d: int, out: int):
        super().__init__()
        self.norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.linear = nn.Linear(d, out)

    def forward(self, x: torch.Tensor, mod: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        shift, scale1 = mod  # the 2 chunks of self.ada(c) as _as_modulation gives them, (B or 1, 1, C) each
        return self.linear(modulate(self.norm(x), shift, scale1))  # (B, A, out)


class TrajectoryDiT(nn.Module):
    """Joint multi-agent trajectory generator: ``encode`` once, then ``denoise`` per step."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, T, D = cfg.d_model, cfg.horizon, cfg.features.state_dim
        self.encoder = ContextEncoder(cfg)
        d_in = T * D + (T * D + T if cfg.conditional else 0)
        self.x_in = nn.Linear(d_in, d)
        self.agent_proj = nn.Linear(d, d)
        self.t_embed = TimestepEmbedder(d)
        self.blocks = nn.ModuleList([DiTBlock(d, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.dit_blocks)])
        self.final = FinalLayer(d, T * D)
        self.initialize_weights()
        self._cond_cache: dict[tuple, tuple] = {}
        self._cond_version = -1
        self._cond_params: list[torch.Tensor] | None = None
        self._pre_cache: dict[tuple, tuple] = {}
        self._mask_memo: dict[int, tuple] = {}

    def _apply(self, fn, *args, **kwargs):
        """``to``, ``float``, ... may replace parameters: forget the cached modulations and their inputs."""
        self._cond_cache, self._cond_version, self._cond_params, self._pre_cache = {}, -1, None, {}
        return super()._apply(fn, *args, **kwargs)

    def initialize_weights(self):
        def basic(m):
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

        self.apply(basic)
        nn.init.normal_(self.t_embed.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embed.mlp[2].weight, std=0.02)
        # adaLN-Zero: every block starts as the identity (gates = 0), and the output layer is zero,
        # so the untrained denoiser is exactly its parameterisation's skip path (c_skip * x_h).
        for blk in self.blocks:
            nn.init.zeros_(blk.ada[-1].weight)
            nn.init.zeros_(blk.ada[-1].bias)
        nn.init.zeros_(self.final.ada[-1].weight)
        nn.init.zeros_(self.final.ada[-1].bias)
        nn.init.zeros_(self.final.linear.weight)
        nn.init.zeros_(self.final.linear.bias)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def encode(self, feats: Features, memo: dict | None = None) -> EncodedContext:
        """memo: shared by the models encoding one scene (``ContextEncoder._encode``)."""
        tokens, mask = self.encoder(feats, memo)  # (Bc, N, C), (Bc, N)
        A = feats.gen_mask.shape[1]
        agent_tokens = self.agent_proj(tokens[:, :A])  # (Bc, A, C)
        kv = tuple(blk.cross.project_kv(tokens) for blk in self.blocks)
        return EncodedContext(tokens=tokens, mask=mask, agent_tokens=agent_tokens, kv=kv)

    def time_conditioning(self, h: torch.Tensor) -> tuple:
        """adaLN modulations for diffusion times h (B,): per block the 9 chunks of ``ada(c)``, then the final
        layer's (shift, scale); c = t_embed(h). Each (B, 1, C), scales as 1 + scale (``_as_modulation``)."""
        c = self.t_embed(h)  # (B, C)
        blocks = tuple(_as_modulation(blk.ada(c).chunk(9, dim=-1)) for blk in self.blocks)
        return blocks + (_as_modulation(self.final.ada(c).chunk(2, dim=-1)),)

    @staticmethod
    def _one_time(h: torch.Tensor) -> bool:
        """Inference with one diffusion time for the whole batch: what the per-time caches may serve."""
        if torch.is_grad_enabled() or h.numel() == 0:
            return False
        return h.numel() == 1 or not bool((h != h[0]).any())

    @staticmethod
    def _cached(cache: dict, key: tuple, make):
        """cache[key], made on a miss; bounded (a few time grids are in use at once)."""
        value = cache.get(key)
        if value is None:
            if len(cache) >= 1024:
                cache.clear()
            value = cache[key] = make()
        return value

    def _conditioning(self, h: torch.Tensor) -> tuple:
        """``time_conditioning``, cached at inference. A sampler's batch shares one time and its grid is the
        same every tick, so the modulations are computed once per distinct time (on one row, broadcast over
        the batch) and reused until a parameter changes (in-place updates bump ``_version``: EMA, training)."""
        if not self._one_time(h):
            return self.time_conditioning(h)
        if self._cond_params is None:  # the parameters the modulations read (``_apply`` resets the list)
            modules = (self.t_embed, self.final.ada, *(b.ada for b in self.blocks))
            self._cond_params = [p for m in modules for p in m.parameters()]
        version = sum(p._version for p in self._cond_params)
        if version != self._cond_version:
            self._cond_cache.clear()
            self._cond_version = version
        key = (h.view(-1)[0].item(), h.device, h.dtype)
        return self._cached(self._cond_cache, key, lambda: self.time_conditioning(h[:1]))  # (1, 1, C) chunks

    def _precondition(self, schedule: VPSchedule, h: torch.Tensor) -> tuple:
        """``schedule.precondition(h)``, cached at inference like ``_conditioning``: a sampler's batch shares one
        time, so the coefficients are computed once per (schedule, time) on one row and broadcast."""
        if not self._one_time(h):
            return schedule.precondition(h)
        key = (schedule, float(h[0]), h.device, h.dtype)
        return self._cached(self._pre_cache, key, lambda: schedule.precondition(h[:1]))  # (1,) each

    def _valid_agents(self, agent_mask: torch.Tensor) -> int:
        return self._mask_facts(agent_mask)[0]  # valid agents come first: padding slots are skipped

    def _mask_facts(self, mask: torch.Tensor) -> tuple[int, torch.Tensor, bool, bool]:
        """(n = the most valid slots of a row, mask[:, :n], whether that cut is all valid, whether mask is) of a
        bool mask (B, A) whose valid slots come first. Memoised by identity at inference with FAST_INFERENCE (a
        sampler passes the same masks at every step; they are not changed in place), the cut too, so that the
        padding-cut call finds its facts: 4 host syncs a step fewer."""
        hit = self._mask_memo.get(id(mask))
        if hit is not None and hit[0] is mask:
            return hit[1]
        n = int(mask.sum(1).max())
        cut = mask[:, :n]
        cut_all = bool(cut.all())
        facts = (n, cut, cut_all, cut_all and n == mask.shape[1])
        if FAST_INFERENCE and not torch.is_grad_enabled():
            if len(self._mask_memo) >= 64:
                self._mask_memo.clear()
            self._mask_memo[id(mask)] = (mask, facts)
            self._mask_memo[id(cut)] = (cut, (n, cut, cut_all, cut_all))
        return facts

    def known_embedding(self, ctx: EncodedContext, agent_mask, known_mask=None, known_values=None) -> torch.Tensor:
        """G_full's input embedding minus its noisy-state part, (B, n, C) for the n valid agent slots: the known
        frames' projection + bias + the agents' history tokens. It is the same at every step of a stage, so the
        sampler computes it once and passes it to ``forward`` as ``known_emb`` (the same sum as the one input
        projection, split in two: equal to float rounding)."""
        n = self._valid_agents(agent_mask)
        T, D = self.cfg.horizon, self.cfg.features.state_dim
        B = known_mask.shape[0] if known_mask is not None else agent_mask.shape[0]
        if known_mask is None:
            known_mask = ctx.tokens.new_zeros(B, T)
            known_values = ctx.tokens.new_zeros(B, n, T, D)
        kv_in = (known_values[:, :n] * known_mask[:, None, :, None]).flatten(2)  # (B, n, T*D)
        cond = torch.cat([kv_in, known_mask[:, None, :].expand(B, n, T)], -1)  # (B, n, T*D + T)
        return F.linear(cond, self.x_in.weight[:, T * D :], self.x_in.bias) + ctx.agent_tokens[:, :n]  # (B, n, C)

    def forward(self, x, h, ctx: EncodedContext, agent_mask, known_mask=None, known_values=None, known_emb=None):
        """Raw network output F (B, A, T, D).

        x (B, A, T, D) noisy state (model units), h (B,) diffusion time, agent_mask (B or 1, A) bool,
        known_mask (B, T) float {0, 1}, known_values (B, A, T, D) clean known frames (G_full only), or instead
        of those two known_emb = ``known_embedding(...)`` (B, n, C), computed once per stage.
        """
        B, A, T, D = x.shape
        n, cut, _, _ = self._mask_facts(agent_mask)
        if n < A:
            kv_n = None if known_values is None else known_values[:, :n]
            ctx_n = EncodedContext(ctx.tokens, ctx.mask, ctx.agent_tokens[:, :n], ctx.kv)
            out = x.new_zeros(B, A, T, D)  # padding slots: zero = constant velocity in model units
            out[:, :n] = self(x[:, :n], h, ctx_n, cut, known_mask, kv_n, known_emb)  # (B, n, T, D)
            return out  # (B, A, T, D)
        inp = x.flatten(2)  # (B, A, T*D)
        if known_emb is not None and self.cfg.conditional:
            tok = torch.addmm(known_emb.flatten(0, 1), inp.flatten(0, 1), self.x_in.weight[:, : T * D].t())
            return self._blocks(tok.view(B, A, -1), h, ctx, agent_mask).view(B, A, T, D).to(x.dtype)
        if self.cfg.conditional:
            if known_mask is None:
                known_mask = x.new_zeros(B, T)
                known_values = torch.zeros_like(x)
            kv_in = (known_values * known_mask[:, None, :, None]).flatten(2)  # (B, A, T*D)
            m_in = known_mask[:, None, :].expand(B, A, T)  # (B, A, T)
            inp = torch.cat([inp, kv_in, m_in], -1)  # (B, A, 2*T*D + T)
        tok = self.x_in(inp) + ctx.agent_tokens  # (B, A, C)
        return self._blocks(tok, h, ctx, agent_mask).view(B, A, T, D).to(x.dtype)  # fp32 under bf16 autocast

    def _blocks(self, tok, h, ctx: EncodedContext, agent_mask) -> torch.Tensor:
        """Input tokens (B, A, C) -> the DiT blocks and the final layer -> (B, A, T*D)."""
        *mods, final = self._conditioning(h)  # per block 9 x (B or 1, 1, C); final 2 x (B or 1, 1, C)
        # an all-valid mask (one scene's, after the padding cut) is dropped: SDPA's unmasked path, bitwise equal
        ctx_mask = ctx.mask
        if FAST_INFERENCE and not torch.is_grad_enabled():
            agent_mask = None if self._mask_facts(agent_mask)[3] else agent_mask
            ctx_mask = None if self._mask_facts(ctx_mask)[3] else ctx_mask
        for blk, kv, mod in zip(self.blocks, ctx.kv, mods):
            tok = blk(tok, mod, agent_mask, kv, ctx_mask)  # (B, A, C)
        return self.final(tok, final)  # (B, A, T*D)

    def denoise(
        self, x, h, ctx, agent_mask, schedule: VPSchedule, known_mask=None, known_values=None, known_emb=None, net=None
    ):
        """x0 estimate (B, A, T, D) = c_skip(h) x + c_out(h) F(c_in(h) x, h). net(x, h): this denoiser on another
        runtime, prepared for this context (``core.graph_denoiser``), used in its place."""
        if net is not None:
            return net(x, h)  # (B, A, T, D)
        c_in, c_skip, c_out, c_noise = self._precondition(schedule, h)  # (B,) or (1,) each
        x_in = c_in.view(-1, 1, 1, 1) * x
        out = self(x_in, c_noise, ctx, agent_mask, known_mask, known_values, known_emb)  # (B, A, T, D)
        if not schedule.skip:  # c_skip = 0, c_out = 1: the x0 head (same values, two ops fewer per step)
            return out  # (B, A, T, D)
        return c_skip.view(-1, 1, 1, 1) * x + c_out.view(-1, 1, 1, 1) * out  # (B, A, T, D)


def build_model(name: str) -> TrajectoryDiT:
    return TrajectoryDiT(MODEL_CONFIGS[name])
