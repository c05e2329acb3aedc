"""Inference facade over G_shared and G_full: load, encode once, sample anchors and branches.

One CoPlanner round::

    gen = Generator.load()                      # shipped checkpoint in core/checkpoints/
    ctx = gen.encode(build_features(obs))       # context encoders + cross-attention K/V, once
    anchors = gen.sample_shared(ctx, 3, tb)     # (K, A, tb, D)   model units
    futures = gen.sample_full(ctx, anchors, 3, tb)  # (K, N, A, T, D), known frames == anchors
    poses = gen.to_world(futures, ctx.feats)    # (K, N, A, T, 3) [x, y, heading] world

All K * N samples of a stage are batched into one forward per denoising step, on ONNX Runtime where it is
installed (``core.graph_denoiser``), on torch otherwise. This module loads torch (and onnxruntime) at import:
it is the lazy torch boundary, imported only where a generator is needed.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open

from . import graph_denoiser, runtime
from . import model as model_module
from .checkpoint_integrity import (
    CHECKPOINT_DIR,
    DIGESTS_KEY,
    MODEL_NAMES,
    check_finite,
    check_model_config,
    check_schedule,
    read_info,
)
from .device import resolve_device
from .diffusion import VPSchedule
from .errors import CheckpointError, NonFiniteOutputError
from .features import FeatureConfig, Features, build_features, position_scale, to_world
from .model import MODEL_CONFIGS, EncodedContext, ModelConfig, TrajectoryDiT
from .noise import Noise
from .plausibility import Guidance
from .runtime import known_embedding
from .sampler import SAMPLERS, STRATEGIES, BoundaryShift, KnownFrames, SamplerConfig, _levels, time_grid

_threads_lock = threading.Lock()
_threads_state = [0, 1]  # [generator calls in progress, torch's thread count before the first of them]


@contextmanager
def one_thread():
    """torch on one thread for a generator call on the CPU, restored after the last call in progress ends.

    A tick's tensors are tiny (a (9, 10, 400) linear, a reduction over a few thousand lane points): a second
    OpenMP thread gains nothing on them and, where the other core is busy, each parallel region waits on it
    for a time slice (~24 ms for that linear at 2 threads against 0.3 ms at 1 on the 2-core test machine):
    the round was 2-2.5x slower at 2 threads (issue 38). Samples are then the same at every thread count."""
    with _threads_lock:
        if _threads_state[0] == 0:
            _threads_state[1] = torch.get_num_threads()
            if _threads_state[1] != 1:
                torch.set_num_threads(1)
        _threads_state[0] += 1
    try:
        yield
    finally:
        with _threads_lock:
            _threads_state[0] -= 1
            if _threads_state[0] == 0 and _threads_state[1] != 1:
                torch.set_num_threads(_threads_state[1])


@dataclass(frozen=True)
class Context:
    """Everything reused across denoising steps and samples of one planning tick."""

    feats: Features
    shared: EncodedContext
    full: EncodedContext


def _patched(*models) -> bool:
    """Whether a method of the models or their encoders is replaced on the instance (a callable in its dict)."""
    return any(callable(v) for m in models for part in (m, m.encoder) for v in vars(part).values())


def _randn(shape, generator) -> torch.Tensor:
    """Initial noise from ``generator``: a torch.Generator's stream, or a ``core.noise.Noise`` (the same stream,
    drawn without torch: the CoPlanner's, shared with GraphRuntime)."""
    if isinstance(generator, Noise):
        return torch.from_numpy(generator.randn(shape))
    return torch.randn(shape, generator=generator)


def _model_config_from_dict(d: dict) -> ModelConfig:
    d = dict(d)
    feats = FeatureConfig(**d.pop("features", {}))
    d.setdefault("derived_agent_features", False)  # checkpoints from before the derived agent cues
    d.setdefault("stop_line_features", False)  # ... and from before the stop-line cues (2026-12-18)
    names = {f.name for f in fields(ModelConfig)}
    return ModelConfig(**{k: v for k, v in d.items() if k in names}, features=feats)


def load_model(file: Path, name: str, info: dict | None = None) -> TrajectoryDiT:
    """Build ``name`` from the config stored in ``file`` and load its weights (safetensors only).

    info: the folder's config.json, whose ``models.<name>`` the metadata must agree with. Non-finite
    weights and metadata outside its schema are refused (``core.checkpoint_integrity``)."""
    if not file.is_file():
        raise CheckpointError(f"{file}: checkpoint file not found")
    try:
        with safe_open(str(file), "pt") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{file}: corrupt or not a safetensors file ({err})") from None
    try:
        raw = json.loads(meta["config"]) if "config" in meta else None
        if raw is not None:
            check_model_config(file, name, raw, info or {})
        cfg = _model_config_from_dict(raw) if raw is not None else MODEL_CONFIGS[name]
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{file}: unreadable model config in metadata ({err})") from None
    if cfg.features != FeatureConfig():
        raise CheckpointError(
            f"{file}: trained with feature config {asdict(cfg.features)}, code has {asdict(FeatureConfig())}"
        )
    model = TrajectoryDiT(cfg)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    extra = sorted(set(state) - set(expected))
    bad = [k for k in expected if k in state and state[k].shape != expected[k].shape]
    if missing or extra or bad:
        detail = "; ".join(
            s
            for s in (
                f"missing {missing[:3]}" if missing else "",
                f"unexpected {extra[:3]}" if extra else "",
                f"shape mismatch {[(k, tuple(state[k].shape), tuple(expected[k].shape)) for k in bad[:3]]}"
                if bad
                else "",
            )
            if s
        )
        raise CheckpointError(f"{file}: does not match model {name} ({detail})")
    check_finite(file, state)
    model.load_state_dict(state)
    return model.eval().requires_grad_(False)


class Generator:
    """G_shared (short-term joint segment, 6 s, cut to t_b) and G_full (8 s, pivot-conditioned)."""

    def __init__(
        self,
        shared: TrajectoryDiT,
        full: TrajectoryDiT,
        schedule: VPSchedule = VPSchedule(),
        sampler: str = "dpmpp_2m",
        sampler_config: SamplerConfig = SamplerConfig(),
        info: dict | None = None,
    ):
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r} (allowed: {', '.join(SAMPLERS)})")
        self.shared, self.full = shared.eval(), full.eval()
        self.schedule, self.sampler, self.sampler_config = schedule, sampler, sampler_config
        self.info = info or {}
        self._graphs: dict[int, graph_denoiser.GraphDenoiser] = {}  # per model, built on its first stage
        self._grids: dict[tuple, torch.Tensor] = {}  # (schedule, steps, sampler config) -> the time grid
        self._runtime: tuple | None = None  # (its graphs, core.runtime.GraphRuntime) of ``runtime``
        self.folder = CHECKPOINT_DIR  # where the weights came from (``load``): the runtime's torch fallback

    # ------------------------------------------------------------------ loading

    @classmethod
    def load(cls, path: str | Path | None = None, sampler: str = "dpmpp_2m", device: str | None = None) -> Generator:
        """Load from a checkpoint folder (G_shared.safetensors, G_full.safetensors, config.json); device: where
        the models run ("cpu" default, "cuda"; ``core.device.resolve_device``)."""
        dev = resolve_device(device)
        folder, info = read_info(path)  # config.json and its schedule checked, tensor files against their digests
        cfg_file = folder / "config.json"
        schedule = VPSchedule(**check_schedule(cfg_file, info["schedule"])) if "schedule" in info else VPSchedule()
        models = {n: load_model(folder / f"{n}.safetensors", n, info) for n in MODEL_NAMES}
        for n, m in models.items():  # the verified file digest names the weights of its graphs (no re-hash)
            graph_denoiser.name_weights(m, (info.get(DIGESTS_KEY) or {}).get(f"{n}.safetensors"))
        if models["G_full"].cfg.conditional is False or models["G_shared"].cfg.conditional:
            raise CheckpointError(f"{folder}: G_full must be conditional and G_shared unconditional")
        gen = cls(models["G_shared"].to(dev), models["G_full"].to(dev), schedule, sampler, info=info)
        gen.folder = folder
        return gen

    # ------------------------------------------------------------------ shapes

    @property
    def feature_config(self) -> FeatureConfig:
        return self.full.cfg.features

    @property
    def num_agents(self) -> int:
        """A (ego + generated agents)."""
        return self.feature_config.num_agents

    @property
    def horizon(self) -> int:
        """T frames of G_full (80)."""
        return self.full.cfg.horizon

    @property
    def max_tb_frames(self) -> int:
        """Longest pivot G_shared was trained for (60 frames = 6 s)."""
        return self.shared.cfg.horizon

    @property
    def device(self) -> torch.device:
        """Where the models run; inputs move there, samples come back on the CPU."""
        return self.full.x_in.weight.device

    def num_params(self) -> dict[str, int]:
        return {"G_shared": self.shared.num_params(), "G_full": self.full.num_params()}

    def runtime(self):
        """This generator's CPU graph path as a torch-free ``core.runtime.GraphRuntime`` (the same samples, bit for
        bit), or None where the graph path does not run (``_graph``: no onnxruntime, off the CPU, a replaced
        forward, ...), a model's method is replaced on the instance (a test's hook: the runtime would not call it)
        or the solver is not the default dpmpp_2m. Rebuilt when a graph is (its weights changed); its
        file is written to the cache for a later torch-free process only for the checkpoint's own weights."""
        if self.sampler != "dpmpp_2m" or self.sampler_config != SamplerConfig():
            return None
        graphs = tuple(self._graph(m) for m in (self.shared, self.full))
        if None in graphs or _patched(self.shared, self.full):
            return None
        hit = self._runtime
        if hit is None or any(a is not b for a, b in zip(hit[0], graphs)):
            arrays = self._runtime_arrays(graphs)
            key = runtime.runtime_key(self.info)
            if key is not None and all(graph_denoiser.is_checkpoint(m) for m in (self.shared, self.full)):
                file = runtime.cache_dir() / f"{key}-runtime.npz"  # for the next process
                if not file.is_file() and runtime.write(file, arrays):
                    graph_denoiser.prune(file.parent)
            sessions = {n: (g.session("encoder"), g.session("net")) for n, g in zip(MODEL_NAMES, graphs)}
            rt = runtime.from_arrays(arrays, self.info, self.folder, sessions)
            rt._torch = self
            hit = self._runtime = (graphs, rt)
        return hit[1]

    def _runtime_arrays(self, graphs) -> dict[str, np.ndarray]:
        """A runtime file's arrays (``core.runtime``): per model its ModelConfig, its two graphs, G_full's known-frame
        weights, and per time of every ``runtime.STEPS`` grid the step's coefficients and modulations as the graph
        path computes them (``GraphDenoiser._step``); per grid its levels and the solver's expm1(-h)."""
        out: dict[str, np.ndarray] = {"format": np.array(runtime.FORMAT)}
        configs = {name: asdict(m.cfg) for name, m in zip(MODEL_NAMES, (self.shared, self.full))}
        out["models"] = np.array(json.dumps(configs))
        for steps in runtime.STEPS:
            times = self._times(steps)
            alphas, sigmas, lams = _levels(self.schedule, times)
            phis = [torch.expm1(torch.tensor(lams[i] - lams[i + 1], dtype=torch.float64)).item() for i in range(steps - 1)]  # fmt: skip
            grid = {"times": times.numpy(), "alphas": alphas, "sigmas": sigmas, "lams": lams, "phis": phis + [0.0]}
            out.update({f"grid{steps}.{k}": np.asarray(v, np.float64) for k, v in grid.items()})
        times = sorted({float(t) for s in runtime.STEPS for t in out[f"grid{s}.times"].astype(np.float32)})
        for name, model, graph in zip(MODEL_NAMES, (self.shared, self.full), graphs):
            out[f"{name}.encoder"] = np.frombuffer(graph._bytes["encoder"], np.uint8)
            out[f"{name}.net"] = np.frombuffer(graph._bytes["net"], np.uint8)
            rows = [graph._step(self.schedule, torch.full((1,), t, dtype=torch.float32)) for t in times]
            out[f"{name}.times"] = np.asarray(times, np.float32)
            for j, part in enumerate(("c_in", "c_skip", "c_out")):
                out[f"{name}.{part}"] = np.stack([r[j].reshape(-1).numpy() for r in rows])
            out[f"{name}.mods"] = np.stack([r[3] for r in rows])
            if model.cfg.conditional:
                T, D = model.cfg.horizon, model.cfg.features.state_dim
                out[f"{name}.known_w"] = model.x_in.weight[:, T * D :].numpy().copy()
                out[f"{name}.known_b"] = model.x_in.bias.numpy().copy()
        return out

    # ------------------------------------------------------------------ inference

    @one_thread()
    def build_features(self, obs) -> Features:
        return build_features(obs, self.feature_config)

    def to_world(self, x, feats: Features, **subset) -> np.ndarray:
        """Model units (..., A, T, D) -> world poses (..., A, T, 3); ego rows rear axle, agents box centres.
        ``subset``: ``features.to_world``'s agents / frames / heading."""
        return to_world(x, feats, self.feature_config, **subset)

    @one_thread()
    @torch.inference_mode()
    def encode(self, feats: Features) -> Context:
        """Run both context encoders once (batch 1), caching the cross-attention keys/values."""
        if feats.batch_size != 1:
            raise ValueError(f"encode expects features of one scene (batch 1), got batch {feats.batch_size}")
        feats = feats.to(self.device) if self.device.type != "cpu" else feats
        memo: dict = {}  # the agent cues both encoders append, derived once
        shared, full = (self._graph(m, feats.batch_size) for m in (self.shared, self.full))
        return Context(
            feats=feats,
            shared=shared.encode(feats, memo) if shared else self.shared.encode(feats, memo),
            full=full.encode(feats, memo) if full else self.full.encode(feats, memo),
        )

    def _times(self, steps: int) -> torch.Tensor:
        """The sampler's grid, computed once per (schedule, steps, sampler config): ~0.1 ms a stage otherwise."""
        c = self.sampler_config
        key = (self.schedule, steps, c)
        grid = self._grids.get(key)
        if grid is None:
            grid = self._grids[key] = time_grid(self.schedule, steps, c.t_max, c.t_last, c.skip)
        return grid.clone()  # the sampler's own (a callback could change it in place)

    def _run(self, model, enc, feats, x, known, steps, generator, callback, stage, extra=None, guidance=None,
             frozen=None):  # fmt: skip
        agent_mask = feats.gen_mask
        prepared = None if guidance is None else guidance.prepare(feats, x.shape[2], self.feature_config)
        calls = [0]

        def finite(x0, what, total=None):
            # every element counts: one NaN in a padded slot or an overwritten known frame can vanish from
            # the final sample, and the plan would then rest on a model that has failed. total: x0's sum where
            # the graph gives it (``graph_denoiser.Stage.total``): finite, so is every element
            if total is None:  # a sum is ~10x cheaper than isfinite().all() here, and finite only if every element is
                total = float(x0.sum())
            if math.isfinite(total) or bool(torch.isfinite(x0).all()):  # a non-finite sum can be an overflow
                return x0
            bad = int((~torch.isfinite(x0)).sum())  # the count only where it is needed
            raise NonFiniteOutputError(f"{stage}: {bad} of {x0.numel()} elements of {what} {calls[0]} are non-finite")

        # the network on ONNX Runtime (``_graph``) where the agents' padding cut is all valid, else on torch
        graph = self._graph(model, enc.mask.shape[0], x.dtype)
        n, _, cut_all, _ = model._mask_facts(agent_mask)
        on_graph = graph is not None and cut_all
        once = model.cfg.conditional and model_module.FAST_INFERENCE
        known_emb = None
        if once and on_graph:  # once a stage, in numpy as GraphRuntime computes it (the same bits)
            T, D = model.cfg.horizon, self.feature_config.state_dim
            w, b = (p.detach().numpy() for p in (model.x_in.weight[:, T * D :], model.x_in.bias))
            known_emb = torch.from_numpy(
                known_embedding(extra[0].numpy(), extra[1].numpy(), n, w, b, enc.agent_tokens.numpy())
            )
        elif once:
            known_emb = model.known_embedding(enc, agent_mask, *extra)
        net = None
        if on_graph:
            net = graph.stage(enc, known_emb if model.cfg.conditional else enc.agent_tokens[:, :n], self.schedule)

        def denoise(xt, h):
            calls[0] += 1
            if net is not None:
                x0 = model.denoise(xt, h, enc, agent_mask, self.schedule, net=net)  # (B, A, T, D), on ONNX Runtime
            elif once:
                x0 = model.denoise(xt, h, enc, agent_mask, self.schedule, known_emb=known_emb)  # (B, A, T, D)
            elif model.cfg.conditional:
                x0 = model.denoise(xt, h, enc, agent_mask, self.schedule, *extra)  # (B, A, T, D)
            else:
                x0 = model.denoise(xt, h, enc, agent_mask, self.schedule)  # (B, A, T, D)
            finite(x0, "model output", net.total if net is not None and x0 is net.out else None)
            if guidance is None:
                return x0
            alpha = float(self.schedule.alpha(h[:1].double()))
            return finite(guidance(x0, feats, alpha, frozen, self.feature_config, scene=prepared), "guided output")

        cb = None if callback is None else (lambda ev: callback(dict(ev, stage=stage)))
        out = SAMPLERS[self.sampler](denoise, x, self._times(steps), self.schedule, known, generator, cb)
        if not math.isfinite(float(out.sum())) and not bool(torch.isfinite(out).all()):  # as ``finite``
            raise NonFiniteOutputError(f"{stage}: the generator produced non-finite values")
        return out.cpu()

    def _graph(self, model, batch: int = 1, dtype=torch.float32):
        """``model``'s networks on ONNX Runtime (``core.graph_denoiser``), or None for the torch path: without
        onnxruntime (or its export), off the CPU, for another dtype or several scenes, or a replaced forward."""
        if not (graph_denoiser.GRAPH and graph_denoiser.ort is not None and model_module.FAST_INFERENCE):
            return None
        if self.device.type != "cpu" or dtype != torch.float32 or batch != 1:
            return None
        if "forward" in vars(model) or "forward" in vars(model.encoder):  # replaced on the instance (a hook):
            return None  # the graph is the class's forward, so the replacement runs on the torch path
        graph = self._graphs.get(id(model))
        if graph is None or graph.model is not model or graph.weights != graph_denoiser.weights_state(model):
            try:
                graph = graph_denoiser.GraphDenoiser(model)
            except graph_denoiser.ExportError:  # e.g. the onnx package is missing: the torch path, for good
                graph_denoiser.GRAPH = False
                return None
            self._graphs[id(model)] = graph
        return graph

    @one_thread()
    @torch.inference_mode()
    def sample_shared(
        self,
        ctx: Context,
        num: int,
        tb_frames: int,
        steps: int = 10,
        generator: torch.Generator | None = None,
        callback: Callable[[dict], None] | None = None,
        guidance: Guidance | None = None,
    ) -> torch.Tensor:
        """K = num joint short-term segments (num, A, tb_frames, D), model units (G_shared, cut to t_b).

        guidance: collision guidance of every step's x0 estimate (``core.plausibility.Guidance``)."""
        if not 1 <= tb_frames <= self.max_tb_frames:
            raise ValueError(f"tb_frames must be in [1, {self.max_tb_frames}], got {tb_frames}")
        A, T, D = self.num_agents, self.shared.cfg.horizon, self.feature_config.state_dim
        x = _randn((num, A, T, D), generator).to(self.device)  # (K, A, T, D), the CPU stream
        out = self._run(
            self.shared, ctx.shared, ctx.feats, x, None, steps, generator, callback, "shared", None, guidance
        )
        return out[:, :, :tb_frames].clone()  # (K, A, tb, D)

    @one_thread()
    @torch.inference_mode()
    def sample_full(
        self,
        ctx: Context,
        anchors: torch.Tensor | None,
        num_per_anchor: int,
        tb_frames: int,
        steps: int = 10,
        strategy: str = "pivot",
        generator: torch.Generator | None = None,
        callback: Callable[[dict], None] | None = None,
        continuity: bool = False,
        condition: bool = True,
        guidance: Guidance | None = None,
    ) -> torch.Tensor:
        """Full-horizon joint futures (K, N, A, T, D), model units.

        anchors (K, A, tb_frames, D) for "pivot" (Algorithm 1) and "direct"; "regular" ignores anchors
        and returns (1, N, A, T, D) independent unconditional samples. continuity: move each branch after
        t_b so that it continues from its anchor's last frame (``sampler.BoundaryShift``). condition=False
        withholds the anchor from G_full's conditioning channel, so that only the strategy's overwrite of
        the state enforces it (Algorithm 1 with an unconditional model; an ablation, see docs/design.md).
        guidance: collision guidance of every step's x0 estimate (``core.plausibility.Guidance``); the
        known frames [0, t_b) of pivot / direct branches are left where the anchor has them.
        """
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {strategy!r} (allowed: {', '.join(STRATEGIES)})")
        A, T, D = self.num_agents, self.horizon, self.feature_config.state_dim
        N, dev = num_per_anchor, self.device
        if strategy == "regular" or anchors is None:
            if strategy != "regular":
                raise ValueError(f"strategy {strategy!r} needs anchors (K, A, tb_frames, D)")
            K, hook, frozen = 1, None, None
            known_mask, values = torch.zeros(N, T, device=dev), torch.zeros(N, A, T, D, device=dev)
        else:
            anchors = torch.as_tensor(anchors)  # numpy anchors (a carried anchor, GraphRuntime's) too
            K, tb = anchors.shape[0], anchors.shape[2]
            if anchors.shape[1:] != (A, tb_frames, D):
                raise ValueError(f"anchors must be (K, {A}, {tb_frames}, {D}), got {tuple(anchors.shape)}")
            if not 1 <= tb <= T:
                raise ValueError(f"tb_frames must be in [1, {T}], got {tb}")
            values = torch.zeros(K, A, T, D, device=dev)
            values[:, :, :tb] = anchors.to(dev)
            values = values.repeat_interleave(N, dim=0)  # (K*N, A, T, D)
            mask = frozen = torch.arange(T, device=dev) < tb  # (T,)
            known_mask = mask.float().expand(K * N, T)  # (K*N, T)
            shift = None
            if continuity:
                cfg = self.feature_config
                shift = BoundaryShift(torch.from_numpy(position_scale(T, cfg)).float().to(dev), cfg.heading_scale)
            hook = KnownFrames(mask, values, strategy, shift)
        cond = (known_mask, values) if condition else (torch.zeros_like(known_mask), torch.zeros_like(values))
        x = _randn((K * N, A, T, D), generator).to(dev)  # (K*N, A, T, D), the CPU stream
        out = self._run(
            self.full, ctx.full, ctx.feats, x, hook, steps, generator, callback, "full", cond, guidance, frozen
        )
        return out.view(K, N, A, T, D)  # (K, N, A, T, D)
