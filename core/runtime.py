"""The generator's CPU inference path without torch: its ONNX Runtime graphs, a numpy solver, torch's noise stream.

``core.generator.Generator`` runs the networks of G_shared and G_full on ONNX Runtime (``core.graph_denoiser``), but
it holds torch models, so a process that only plans pays torch's import (1.1-1.5 s, half of ``simulate --ticks 1``;
issue 38). Besides the graphs a CPU tick needs little, and it depends on the checkpoint only: per time of the
solver's grid the step's coefficients and adaLN modulations, the grid's levels, and G_full's known-frame projection.
``Generator.runtime`` computes those once with torch and keeps them, with the graphs, in one file of the graph cache
(``write``); ``load_generator`` opens that file in a later process, whose ticks then import neither torch nor the
models. Where there is none yet it loads the torch Generator, which writes it (tools/warm.sh does, at set-up).

``GraphRuntime`` computes what the Generator's graph path computes, operation for operation, so the two give the
same bits (tests/test_runtime.py): the features and their cues in numpy (``core.features``, bitwise the torch
values), the same graphs with the same inputs, the solver's and the known-frames hook's float32 arithmetic in the
same operations and order, the noise from ``core.noise.Noise`` (torch's CPU stream, bit for bit), and G_full's
known-frame projection in numpy on both paths (``known_embedding``). What it does not compute (collision guidance,
continuity at t_b, another solver or step count) the torch Generator does: ``serves`` says which.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import io
import json
import math
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from .atomic import atomic_write
from .checkpoint_integrity import DIGESTS_KEY, MODEL_NAMES, read_info
from .errors import NonFiniteOutputError
from .features import (
    FeatureConfig,
    Features,
    bottleneck_features,
    build_features,
    derived_agent_features,
    stop_line_features,
    to_world,
)
from .noise import Noise

STEPS = (10,)  # the solver step counts a runtime file holds the grids of (the CoPlanner's default; others: torch)
_CODE = ("graph_denoiser.py", "model.py", "sampler.py", "diffusion.py", "runtime.py", "features.py", "noise.py")
FORMAT = 1  # of the runtime file


# the graphs' cache (core.graph_denoiser's too): ONNX files and runtime files, named by key
CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "coplanner_viz" / "graphs"


def cache_dir() -> Path:
    """The cache folder: core.graph_denoiser's where that module is loaded (a test points it elsewhere)."""
    gd = sys.modules.get("core.graph_denoiser")
    return gd.CACHE_DIR if gd is not None else CACHE_DIR


def _versions() -> str:
    out = []
    for dist in ("torch", "onnxruntime"):
        try:
            out.append(f"{dist} {importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{dist} none")
    return ", ".join(out)


def runtime_key(info: dict) -> str | None:
    """The runtime file's name for a checkpoint: its verified tensor digests, its schedule, the code that exports
    and runs it and the library versions; None for a checkpoint without digests (nothing names its weights)."""
    digests = info.get(DIGESTS_KEY)
    if not isinstance(digests, dict) or not all(isinstance(digests.get(f"{n}.safetensors"), str) for n in MODEL_NAMES):
        return None
    h = hashlib.sha256(f"runtime {FORMAT} {_versions()}".encode())
    for n in MODEL_NAMES:
        h.update(digests[f"{n}.safetensors"].lower().encode())
    h.update(json.dumps(info.get("schedule"), sort_keys=True).encode())
    h.update(json.dumps(info.get("models"), sort_keys=True, default=str).encode())
    here = Path(__file__).resolve().parent
    for name in _CODE:
        h.update((here / name).read_bytes())
    return h.hexdigest()[:24]


def known_embedding(cond_mask: np.ndarray, values: np.ndarray, n: int, weight: np.ndarray, bias: np.ndarray,
                    agent_tokens: np.ndarray) -> np.ndarray:  # fmt: skip
    """G_full's input embedding minus its noisy-state part (B, n, C) (``TrajectoryDiT.known_embedding``), in numpy on
    both inference paths: known frames' projection + bias + the agents' history tokens. cond_mask (B, T) {0, 1},
    values (B, A, T, D), weight (C, T D + T) (x_in's known-frame columns), agent_tokens (1, A, C)."""
    B, T = cond_mask.shape
    kv_in = (values[:, :n] * cond_mask[:, None, :, None]).reshape(B, n, -1)  # (B, n, T*D)
    cond = np.concatenate([kv_in, np.broadcast_to(cond_mask[:, None, :], (B, n, T))], -1)  # (B, n, T*D + T)
    return (cond @ weight.T + bias) + agent_tokens[:, :n]  # (B, n, C)


@dataclass(frozen=True)
class Grid:
    """A solver grid: evaluation times (S,) float64, and per grid point (S + 1, the last clean) alpha, sigma and
    lambda, and per step phi = expm1(-h) (S,), all computed by torch (``sampler._levels``, the solver's expm1)."""

    times: np.ndarray
    alphas: np.ndarray
    sigmas: np.ndarray
    lams: np.ndarray
    phis: np.ndarray


@dataclass
class _Model:
    """One model's graphs and constants."""

    name: str
    horizon: int
    conditional: bool
    cues: tuple[str, ...]  # the agent cues its encoder appends (core.features), in order
    encoder: object  # onnxruntime.InferenceSession
    net: object
    steps: dict  # float32 time -> (c_in, c_skip, c_out (1, 1, 1, 1) float32, mods (20 C,) float32)
    known_w: np.ndarray | None = None  # (C, T D + T) G_full's x_in columns of the known frames and mask
    known_b: np.ndarray | None = None  # (C,)


@dataclass(frozen=True)
class Encoded:
    """One model's encoded context: tokens' mask (1, N), agent tokens (1, A, C), cross-attention k / v per block."""

    mask: np.ndarray
    agent_tokens: np.ndarray
    kv: tuple[np.ndarray, ...]  # k0, v0, k1, v1 (1, heads, N, c)


@dataclass(frozen=True)
class RuntimeContext:
    feats: Features
    shared: Encoded
    full: Encoded


_CUES = {"derived": derived_agent_features, "stop_lines": stop_line_features, "bottleneck": bottleneck_features}


def _cues(cfg: dict) -> tuple[str, ...]:
    flags = ("derived_agent_features", "stop_line_features", "bottleneck_features")
    return tuple(name for name, flag in zip(_CUES, flags) if cfg.get(flag))


def ort_session(data: bytes):
    """An ONNX Runtime session on the calling thread only: a step's graph is ~1-3 ms of small matmuls, which a second
    pool thread does not speed up, and ONNX Runtime's pool threads spin between calls, so on 2 cores beside torch's
    OpenMP pool they made a round 2-2.5x slower at 2 torch threads (issue 38)."""
    import onnxruntime as ort  # lazy: onnx (optional: without it the torch Generator runs its networks on torch)

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # no pool; and never spin
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    opts.log_severity_level = 3  # errors only
    return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])


class GraphRuntime:
    """The Generator's CPU graph path on numpy arrays (module docstring). Same interface as the Generator where the
    CoPlanner uses it; samples are numpy float32 in model units."""

    device = "cpu"
    sampler = "dpmpp_2m"

    def __init__(self, models: dict[str, _Model], grids: dict[int, Grid], configs: dict, info: dict, folder: Path):
        """configs: per model its ModelConfig as a dict; info: the checkpoint's config.json."""
        self.models, self.grids, self.info, self.folder = models, grids, info, folder
        self._torch = None  # the torch Generator (``torch``)
        self._lock = threading.Lock()
        self.feature_config = FeatureConfig(**configs["G_full"]["features"])
        self._skip = bool((info.get("schedule") or {}).get("skip", False))

    # ------------------------------------------------------------------ shapes (as Generator's)
    @property
    def num_agents(self) -> int:
        return self.feature_config.num_agents

    @property
    def horizon(self) -> int:
        return self.models["G_full"].horizon

    @property
    def max_tb_frames(self) -> int:
        return self.models["G_shared"].horizon

    def serves(self, sampling) -> bool:
        """Whether this runtime computes a tick with these sampling knobs (CoPlannerConfig.sampling); else the torch
        Generator does (``torch``)."""
        return not sampling.continuity and not sampling.guidance and sampling.steps in self.grids

    def torch(self):
        """The torch Generator of the same checkpoint (loaded on first use: torch's import)."""
        with self._lock:
            if self._torch is None:
                self._torch = _torch_generator(self.folder, "cpu")
            return self._torch

    # ------------------------------------------------------------------ inference
    def build_features(self, obs) -> Features:
        return build_features(obs, self.feature_config, numpy=True)

    def to_world(self, x, feats: Features, **subset) -> np.ndarray:
        return to_world(x, feats, self.feature_config, **subset)

    def encode(self, feats: Features) -> RuntimeContext:
        """Both encoders once (batch 1): ``ContextEncoder.inputs`` in numpy, then each model's encoder graph."""
        if feats.batch_size != 1:
            raise ValueError(f"encode expects features of one scene (batch 1), got batch {feats.batch_size}")
        A = feats.gen_mask.shape[1]
        na = max(int(feats.agents_mask.sum(1).max()), A)  # ContextEncoder.chunk_plan's cut
        nl = max(int(feats.lanes_mask.sum(1).max()), 1)
        la = np.concatenate([feats.lanes[:, :nl].reshape(1, nl, -1), feats.lanes_attr[:, :nl]], -1)
        ro = np.ascontiguousarray(feats.route.reshape(1, feats.route.shape[1], -1))
        mask = np.concatenate([feats.agents_mask[:, :na], feats.lanes_mask[:, :nl], feats.route_mask], 1)
        mask[:, 0] = True  # the ego token always exists
        memo: dict = {}
        out = {}
        for name, m in self.models.items():
            parts = [feats.agents[:, :na].reshape(1, na, -1), feats.agents_attr[:, :na]]
            for cue in m.cues:
                if cue not in memo:
                    memo[cue] = _CUES[cue](feats, self.feature_config, na)
                parts.append(memo[cue])
            feed = {"a": np.concatenate(parts, -1), "la": la, "ro": ro, "mask": mask}
            _, agent_tokens, *kv = m.encoder.run(None, feed)
            out[name] = Encoded(mask=mask, agent_tokens=agent_tokens, kv=tuple(kv))
        return RuntimeContext(feats=feats, shared=out["G_shared"], full=out["G_full"])

    def sample_shared(self, ctx: RuntimeContext, num: int, tb_frames: int, steps: int = 10, generator=None,
                      callback=None, guidance=None) -> np.ndarray:  # fmt: skip
        """K = num joint short-term segments (num, A, tb_frames, D), model units (``Generator.sample_shared``)."""
        if guidance is not None:
            raise ValueError("GraphRuntime: collision guidance runs on the torch Generator (serves)")
        if not 1 <= tb_frames <= self.max_tb_frames:
            raise ValueError(f"tb_frames must be in [1, {self.max_tb_frames}], got {tb_frames}")
        m = self.models["G_shared"]
        noise = _noise(generator)
        x = noise.randn((num, self.num_agents, m.horizon, self.feature_config.state_dim))
        n = _valid(ctx.feats)
        out = self._run(m, ctx.shared, ctx.shared.agent_tokens[:, :n], x, None, steps, noise, callback, "shared")
        return out[:, :, :tb_frames].copy()

    def sample_full(self, ctx: RuntimeContext, anchors, num_per_anchor: int, tb_frames: int, steps: int = 10,
                    strategy: str = "pivot", generator=None, callback=None, continuity: bool = False,
                    condition: bool = True, guidance=None) -> np.ndarray:  # fmt: skip
        """Full-horizon joint futures (K, N, A, T, D), model units (``Generator.sample_full``)."""
        if guidance is not None or continuity:
            raise ValueError("GraphRuntime: guidance and continuity run on the torch Generator (serves)")
        if strategy not in ("pivot", "direct", "regular"):
            raise ValueError(f"unknown strategy {strategy!r} (allowed: pivot, direct, regular)")
        m, cfg = self.models["G_full"], self.feature_config
        A, T, D, N = self.num_agents, m.horizon, cfg.state_dim, num_per_anchor
        if strategy == "regular" or anchors is None:
            if strategy != "regular":
                raise ValueError(f"strategy {strategy!r} needs anchors (K, A, tb_frames, D)")
            K, hook = 1, None
            known, values = np.zeros((N, T), np.float32), np.zeros((N, A, T, D), np.float32)
        else:
            anchors = np.asarray(anchors, np.float32)
            K, tb = anchors.shape[0], anchors.shape[2]
            if anchors.shape[1:] != (A, tb_frames, D):
                raise ValueError(f"anchors must be (K, {A}, {tb_frames}, {D}), got {tuple(anchors.shape)}")
            values = np.zeros((K, A, T, D), np.float32)
            values[:, :, :tb] = anchors
            values = np.repeat(values, N, axis=0)  # (K*N, A, T, D)
            known = np.broadcast_to((np.arange(T) < tb).astype(np.float32), (K * N, T))
            hook = _KnownPrefix(values, tb, 1 if strategy == "direct" else 2)
        if not condition:
            known, values = np.zeros_like(known), np.zeros_like(values)
        noise = _noise(generator)
        x = noise.randn((K * N, A, T, D))
        n = _valid(ctx.feats)
        tok = known_embedding(np.ascontiguousarray(known), values, n, m.known_w, m.known_b, ctx.full.agent_tokens)
        out = self._run(m, ctx.full, tok, x, hook, steps, noise, callback, "full")
        return out.reshape(K, N, A, T, D)

    def _run(self, m: _Model, enc: Encoded, tok_in, x, hook, steps, noise, callback, stage):
        """DPM-Solver++(2M) over the model's step graph: ``sampler.sample_dpmpp_2m`` with ``Generator._run``'s checks,
        in the same float32 operations."""
        grid = self.grids.get(steps)
        if grid is None:
            raise ValueError(f"GraphRuntime: no grid for {steps} solver steps (serves)")
        pads = np.array([0, 0, 0, 0, 0, x.shape[1] - tok_in.shape[1], 0, 0], np.int64)
        feed = {"tok_in": np.ascontiguousarray(tok_in, np.float32), "ctx_mask": enc.mask, "pads": pads}
        feed.update(zip(("k0", "v0", "k1", "v1"), enc.kv))
        S, times = len(grid.times), grid.times
        alphas, sigmas, lams = grid.alphas.tolist(), grid.sigmas.tolist(), grid.lams.tolist()
        mode, anchor, tb = (0, x, 0) if hook is None else (hook.mode, hook.anchor, hook.tb)
        # the hook on the initial state (``_start``) and its scaled input: the kernel's "last step" copies x0 = x
        eps = noise.randn((*x.shape[:2], tb, x.shape[3])) if mode == 2 else _NO_EPS
        c_in = m.steps[np.float32(times[0])][0].item()
        x, x_in = _solver_step(x, x, x, *(np.float32(0.0),) * 4, True, True, anchor, eps, tb,
                               np.float32(alphas[0]), np.float32(sigmas[0]), mode, np.float32(c_in))  # fmt: skip
        x0_prev = h_prev = None
        for i in range(S):
            c_in, c_skip, c_out, feed["mods"] = m.steps[np.float32(times[i])]
            feed["x"] = x_in
            out, total = m.net.run(None, feed)
            x0 = c_skip * x + c_out * out if self._skip else out
            if not math.isfinite(float(x0.sum() if self._skip else total)) and not bool(np.isfinite(x0).all()):
                bad = int((~np.isfinite(x0)).sum())  # a non-finite sum can be an overflow: the count only here
                raise NonFiniteOutputError(f"{stage}: {bad} of {x0.size} elements of model output {i + 1} are non-finite")  # fmt: skip
            last = i == S - 1
            first = x0_prev is None
            a = b = s_ = c = 0.0
            if not last:
                h = lams[i + 1] - lams[i]
                if not first:
                    r = h_prev / h
                    a, b = 1.0 + 0.5 / r, 0.5 / r
                s_, c = sigmas[i + 1] / sigmas[i], alphas[i + 1] * float(grid.phis[i])
                h_prev = h
            step_mode = 1 if mode == 2 and last else mode  # the clean level: the anchor itself
            eps = noise.randn((*x.shape[:2], tb, x.shape[3])) if step_mode == 2 else _NO_EPS
            c_next = 0.0 if last else m.steps[np.float32(times[i + 1])][0].item()
            x_new, x_in = _solver_step(
                x, x0, x0 if first else x0_prev, np.float32(a), np.float32(b), np.float32(s_), np.float32(c),
                first, last, anchor, eps, tb, np.float32(alphas[i + 1]), np.float32(sigmas[i + 1]), step_mode,
                np.float32(c_next),
            )  # fmt: skip
            x, x0_prev = x_new, x0
            if callback is not None:
                ev = {"step": i, "num_steps": S, "h": float(times[i + 1]) if i + 1 < S else 0.0,
                      "alpha": alphas[i + 1], "sigma": sigmas[i + 1], "x_t": x, "x0": x0, "stage": stage}  # fmt: skip
                callback(ev)
        if not math.isfinite(float(x.sum())) and not bool(np.isfinite(x).all()):
            raise NonFiniteOutputError(f"{stage}: the generator produced non-finite values")
        return x


@dataclass(frozen=True)
class _KnownPrefix:
    """``sampler.KnownFrames`` for a known prefix [0, tb), applied inside ``_solver_step``: mode 2 (pivot) re-noises
    the anchor to the state's level (noise drawn for the prefix only), mode 1 (direct, and every mode at the clean
    level) overwrites with the clean anchor."""

    anchor: np.ndarray  # (B, A, T, D)
    tb: int
    mode: int


_NO_EPS = np.zeros((1, 1, 1, 1), np.float32)  # eps where a step draws none (one compiled signature)


@numba.njit(cache=True)
def _solver_step(x, x0, x0_prev, a, b, s, c, first, last, anchor, eps, tb, alpha, sigma, mode, c_next):
    """One DPM-Solver++(2M) update, the known-prefix hook and the next step's scaled input in one pass, each element
    through the float32 operations of ``sampler.sample_dpmpp_2m`` and ``KnownFrames`` in their order (bitwise: numba
    contracts nothing without fastmath): d = x0 (first step) or a x0 - b x0_prev, x_new = s x - c d (x0 on the last
    step); then frames < tb: mode 1 the clean anchor, mode 2 alpha anchor + sigma eps (eps (B, A, tb, D)). Returns
    (x_new, c_next x_new), both (B, A, T, D)."""
    B, A, T, D = x.shape
    out = np.empty_like(x)
    scaled = np.empty_like(x)
    xf, x0f, pf = x.reshape(B * A, T * D), x0.reshape(B * A, T * D), x0_prev.reshape(B * A, T * D)
    af = anchor.reshape(anchor.shape[0] * anchor.shape[1], -1)
    of, sf = out.reshape(B * A, T * D), scaled.reshape(B * A, T * D)
    ef = eps.reshape(eps.shape[0] * eps.shape[1], -1)
    known = tb * D if mode else 0  # the prefix's elements of a row: branch-free loops that LLVM vectorises
    for r in range(B * A):
        if mode == 1:
            for q in range(known):
                of[r, q] = af[r, q]
        elif mode == 2:
            for q in range(known):
                of[r, q] = alpha * af[r, q] + sigma * ef[r, q]
        if last:
            for q in range(known, T * D):
                of[r, q] = x0f[r, q]
        elif first:
            for q in range(known, T * D):
                of[r, q] = s * xf[r, q] - c * x0f[r, q]
        else:
            for q in range(known, T * D):
                of[r, q] = s * xf[r, q] - c * (a * x0f[r, q] - b * pf[r, q])
        for q in range(T * D):
            sf[r, q] = c_next * of[r, q]
    return out, scaled


def _noise(generator) -> Noise:
    if generator is None:
        return Noise(int.from_bytes(os.urandom(4), "little"))
    if not isinstance(generator, Noise):
        raise TypeError(f"GraphRuntime draws from a core.noise.Noise, got {type(generator).__name__}")
    return generator


def _valid(feats: Features) -> int:
    """The valid generated-agent slots (they come first; ``TrajectoryDiT._mask_facts``)."""
    mask = feats.gen_mask
    n = int(mask.sum(1).max())
    if not bool(mask[:, :n].all()):
        raise ValueError("GraphRuntime: the generated agents' valid slots must come first")
    return n


# ---------------------------------------------------------------------------- the runtime file


def from_arrays(arrays, info: dict, folder: Path, sessions=None) -> GraphRuntime:
    """The runtime of a runtime file's arrays (``Generator.runtime`` makes them); sessions: per model its (encoder,
    net) ONNX Runtime sessions where the caller has them (else built from the file's graphs)."""
    configs = json.loads(str(arrays["models"]))
    models = {}
    for name in MODEL_NAMES:
        cfg = configs[name]
        enc, net = (
            sessions[name] if sessions else (ort_session(arrays[f"{name}.{p}"].tobytes()) for p in ("encoder", "net"))
        )
        c = [arrays[f"{name}.{p}"] for p in ("c_in", "c_skip", "c_out", "mods")]
        steps = {
            np.float32(t): (c[0][j].reshape(1, 1, 1, 1), c[1][j].reshape(1, 1, 1, 1), c[2][j].reshape(1, 1, 1, 1), c[3][j])
            for j, t in enumerate(arrays[f"{name}.times"])
        }  # fmt: skip
        known = (arrays[f"{name}.known_w"], arrays[f"{name}.known_b"]) if cfg.get("conditional") else (None, None)
        models[name] = _Model(
            name, int(cfg["horizon"]), bool(cfg.get("conditional")), _cues(cfg), enc, net, steps, *known
        )
    grids = {
        s: Grid(*(arrays[f"grid{s}.{k}"] for k in ("times", "alphas", "sigmas", "lams", "phis")))
        for s in STEPS
        if f"grid{s}.times" in arrays
    }
    return GraphRuntime(models, grids, configs, info, folder)


def write(file: Path, arrays: dict[str, np.ndarray]) -> bool:
    """Write a runtime file (``Generator.runtime`` makes its arrays) atomically; False where the cache is read-only."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(file, buf.getvalue())
    except OSError:  # a read-only cache: the next process loads torch again
        return False
    return True


def open_runtime(path: str | Path | None = None) -> GraphRuntime | None:
    """The checkpoint's runtime from the cache, without torch; None where it cannot serve (no runtime file for
    these weights, code and libraries yet, onnxruntime missing, COPLANNER_GRAPH=0) or the file does not load.
    The checkpoint's files are verified against their digests first (CheckpointError, as ``Generator.load``)."""
    if os.environ.get("COPLANNER_GRAPH", "1") == "0" or importlib.util.find_spec("onnxruntime") is None:
        return None
    folder, info = read_info(path)
    key = runtime_key(info)
    if key is None:
        return None
    file = cache_dir() / f"{key}-runtime.npz"
    try:
        with np.load(file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if int(arrays.get("format", -1)) != FORMAT:
            return None
        rt = from_arrays(arrays, info, folder)
    except Exception:  # missing, or damaged (zip, JSON, ONNX Runtime's own types): the torch Generator writes it anew
        return None
    os.utime(file)  # used: core.graph_denoiser.prune keeps the most recently used
    return rt


def load_generator(path: str | Path | None = None, device: str | None = None):
    """What a planner samples with: the checkpoint's ``GraphRuntime`` where one serves this device (the CPU) from the
    cache, else the torch ``Generator`` (which writes the runtime file for the next process)."""
    if (device or "cpu") == "cpu":
        rt = open_runtime(path)
        if rt is not None:
            return rt
    return _torch_generator(path, device)


def _torch_generator(path, device):
    from .generator import Generator  # lazy: torch (the boundary: what the runtime does not serve, or cannot yet)

    return Generator.load(path, device=device)
