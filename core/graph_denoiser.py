"""The generator's networks as ONNX Runtime graphs, two per model: the context encoder and one denoising step.

At inference the torch path dispatches ~150 tensor ops per denoising step from Python; here one step's network
(input projection, the DiT blocks, the final layer) is one exported graph that ONNX Runtime runs in a single
call, and so is the context encoder with its cross-attention key / value projections (once a tick). The sampler,
the known-frames hook, guidance, callbacks, the solver's updates and the encoder's input features stay in torch,
so they, and the generator's random stream, are untouched. What depends on the diffusion time only, c_in /
c_skip / c_out and the adaLN modulations of every block, is computed once per grid time by the torch model and
kept (``GraphDenoiser._step``): a step after the first tick looks them up.

ONNX Runtime sums in another order than torch's kernels: a step's output and the encoder's agree to ~1e-6, a
round's samples within 1e-5, not bitwise (tests/test_graph_denoiser.py). The torch path stays the reference: it
runs where onnxruntime (or the onnx exporter) is missing, on CUDA, for batches of several scenes, with
``core.model.FAST_INFERENCE = False``, ``GRAPH = False`` or COPLANNER_GRAPH=0, and for gradients.

The graphs are exported from the loaded (safetensors) weights and kept in a cache folder under a key that hashes
the weights, this code and the library versions; a cache file is ONNX (protobuf: data, never code), written
atomically, and one that does not load is exported again. A change of the weights in place builds new graphs.
"""

from __future__ import annotations

import hashlib
import io
import os
import warnings
import weakref
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from . import model as model_module
from .atomic import atomic_write
from .model import EncodedContext

try:  # optional: without it the torch path runs
    import onnxruntime as ort
except ImportError:  # pragma: no cover - where onnxruntime is not installed
    ort = None

# False (or COPLANNER_GRAPH=0 in the environment): the torch path everywhere (A/B timing, the tests' reference)
GRAPH = os.environ.get("COPLANNER_GRAPH", "1") != "0"
CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "coplanner_viz" / "graphs"
_INPUTS = ("x", "tok_in", "mods", "k0", "v0", "k1", "v1", "ctx_mask")
_DYNAMIC = {"x": {0: "B", 1: "A"}, "tok_in": {0: "Bt", 1: "n"}, "ctx_mask": {1: "N"}}
_DYNAMIC.update({k: {2: "N"} for k in ("k0", "v0", "k1", "v1")})


class _Net(nn.Module):
    """What is exported: ``TrajectoryDiT.forward`` on one scene's context after its padding cut, the agent mask
    dropped (the cut is all valid) and the time's modulations passed in."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x, tok_in, mods, k0, v0, k1, v1, ctx_mask):
        """x (B, A, T, D) the state scaled by c_in; tok_in (B|1, n, C) the input embedding's constant part (G_full:
        ``known_embedding``, G_shared: the agents' history tokens); mods (20, C): per block the 9 adaLN chunks,
        then the final layer's 2, scales as 1 + scale; k/v (1, h, N, c) per block; ctx_mask (1, N) bool.
        Returns F (B, A, T, D), zero on the A - n padding slots."""
        m = self.model
        B, A, T, D = x.shape
        n = tok_in.shape[1]
        w = m.x_in.weight[:, : T * D]
        if m.cfg.conditional:  # known_embedding holds the bias
            tok = torch.matmul(x[:, :n].flatten(2), w.t()) + tok_in
        else:
            tok = (torch.matmul(x[:, :n].flatten(2), w.t()) + m.x_in.bias) + tok_in
        for j, (blk, kv) in enumerate(zip(m.blocks, ((k0, v0), (k1, v1)))):
            tok = blk(tok, tuple(mods[9 * j + i].view(1, 1, -1) for i in range(9)), None, kv, ctx_mask)
        out = m.final(tok, (mods[-2].view(1, 1, -1), mods[-1].view(1, 1, -1))).view(B, n, T, D)
        return torch.cat([out, x.new_zeros(B, A - n, T, D)], 1)  # (B, A, T, D)


class _Encoder(nn.Module):
    """What is exported for the context: ``TrajectoryDiT.encode``'s network on one scene's cut inputs."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, a, la, ro, mask):
        """``ContextEncoder.inputs`` (1, Na, d_agent), (1, L, d_lane), (1, R, d_route), mask (1, N) -> tokens
        (1, N, C), the generated agents' tokens (1, A, C) and per block the cross-attention k, v (1, h, N, c)."""
        m = self.model
        tokens = m.encoder.network(a, la, ro, mask)
        agent_tokens = m.agent_proj(tokens[:, : m.cfg.features.num_agents])
        (k0, v0), (k1, v1) = (blk.cross.project_kv(tokens) for blk in m.blocks)
        return tokens, agent_tokens, k0, v0, k1, v1


def _example(model, part: str) -> tuple[torch.Tensor, ...]:
    cfg = model.cfg
    A, T, D, C = cfg.features.num_agents, cfg.horizon, cfg.features.state_dim, cfg.d_model
    if part == "encoder":
        enc, R = model.encoder, cfg.features.num_route
        ins = (enc.agent_in.fc1.in_features, enc.lane_in.fc1.in_features, enc.route_in.fc1.in_features)
        mask = torch.ones(1, A + 1 + 5 + R, dtype=torch.bool)
        return torch.zeros(1, A + 1, ins[0]), torch.zeros(1, 5, ins[1]), torch.zeros(1, R, ins[2]), mask
    kv = (torch.zeros(1, cfg.heads, 7, C // cfg.heads) for _ in range(4))
    return (torch.zeros(2, A, T, D), torch.zeros(2, 3, C), torch.zeros(20, C), *kv, torch.ones(1, 7, dtype=torch.bool))


_KV = ("k0", "v0", "k1", "v1")
# per part: the module, input names, output names, dynamic axes (batch, agents, lanes, context tokens)
_PARTS = {
    "net": (_Net, _INPUTS, ("out",), _DYNAMIC),
    "encoder": (
        _Encoder, ("a", "la", "ro", "mask"), ("tokens", "agent_tokens", *_KV),
        {"a": {1: "Na"}, "la": {1: "L"}, "mask": {1: "N"}, "tokens": {1: "N"}, **{k: {2: "N"} for k in _KV}},
    ),
}  # fmt: skip


class ExportError(RuntimeError):
    """The graph could not be exported here (the onnx package missing, an exporter failure)."""


def export(model, part: str = "net") -> bytes:
    """The ONNX model of ``_Net(model)`` (part "net") or ``_Encoder(model)`` ("encoder"), dynamic in batch, agents,
    lanes and context tokens; ExportError if it fails."""
    module, inputs, outputs, dynamic = _PARTS[part]
    if len(model.blocks) != 2:
        raise ValueError(f"the graph is written for 2 DiT blocks, the model has {len(model.blocks)}")
    buf = io.BytesIO()
    fast = model_module.FAST_INFERENCE
    model_module.FAST_INFERENCE = True  # the inference shortcuts (the tanh GELU as a sigmoid) in the graph
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer warnings
            torch.onnx.export(
                module(model), _example(model, part), buf, dynamo=False, input_names=list(inputs),
                output_names=list(outputs), dynamic_axes=dynamic, opset_version=17,
            )  # fmt: skip
    except Exception as err:  # torch.onnx raises several unrelated types
        raise ExportError(f"{part} graph export failed ({type(err).__name__}: {err})") from err
    finally:
        model_module.FAST_INFERENCE = fast
    return buf.getvalue()


def name_weights(model, digest: str | None) -> None:
    """Name ``model``'s weights by ``digest`` (the sha256 of the checkpoint file they were loaded from, checked
    at load) for ``cache_key``, as long as no parameter is replaced or changed in place; None: forget it."""
    if digest is None:
        _names.pop(model, None)
    else:
        _names[model] = (digest, weights_state(model))


_names: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> (weights digest, weights_state)


def cache_key(model) -> str:
    """sha256 over the weights (their checkpoint digest where ``name_weights`` gave one and they are unchanged
    since, else their bytes), the code the graph is traced from and the library versions."""
    h = hashlib.sha256()
    named = _names.get(model)
    if named is not None and named[1] == weights_state(model):
        h.update(f"checkpoint sha256 {named[0]}".encode())
    else:
        for k, v in model.state_dict().items():
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
    h.update(repr(model.cfg).encode())
    for file in (Path(__file__), Path(model_module.__file__)):
        h.update(file.read_bytes())
    h.update(f"{torch.__version__} {ort.__version__ if ort else None}".encode())
    return h.hexdigest()[:24]


def weights_state(model) -> tuple:
    """Which parameter tensors ``model`` has and their in-place versions: a graph is stale once this changes.

    Checked at every encode and stage, so it reads the parameter slots (module, name) listed once per model
    instead of walking the module tree each time (``model.parameters()``: ~1 ms a call here, 4 calls a round):
    a parameter replaced in its slot (a new id) or changed in place (its ``_version``) shows. A submodule
    replaced in the tree after the first call does not: build a new Generator for that."""
    slots = _slots.get(model)
    if slots is None:
        slots = _slots[model] = [(m, name) for m in model.modules() for name in m._parameters]
    return tuple((id(p), getattr(p, "_version", None)) for p in (m._parameters.get(name) for m, name in slots))


_slots: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # model -> its parameter slots (module, name)


class GraphDenoiser:
    """One model's exported encoder and step network, and their ONNX Runtime sessions."""

    def __init__(self, model, cache_dir: Path | None = None):
        """cache_dir: where the exported graphs are kept (None: ``CACHE_DIR``)."""
        self.model = model
        self.weights = weights_state(model)  # the parameters the graphs were exported from
        self._sessions: dict[tuple[str, int], object] = {}  # (part, torch thread count when made) -> session
        key = cache_key(model)
        folder = CACHE_DIR if cache_dir is None else cache_dir
        self._bytes = {part: self._load(folder / f"{key}-{part}.onnx", part) for part in _PARTS}
        self._steps: dict[tuple, tuple] = {}  # (schedule, time) -> coefficients and modulations

    def _load(self, file: Path, part: str) -> bytes:
        """The graph from the cache, or exported (and cached) where there is none or it does not load."""
        threads = torch.get_num_threads()
        if file.is_file():
            data = file.read_bytes()
            try:
                self._sessions[part, threads] = self._session(data, threads)
                return data
            except Exception:  # onnxruntime's errors have no common base: a damaged file is exported again
                pass
        data = export(self.model, part)
        try:
            file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(file, data)
        except OSError:  # a read-only cache: exported on every load
            pass
        return data

    @staticmethod
    def _session(data: bytes, threads: int):
        """A session on the calling thread only, whatever torch's thread count (``threads``, kept for the
        callers): a step's graph is ~1-3 ms of small matmuls, which a second pool thread does not speed up, and
        ONNX Runtime's pool threads spin between calls, so on 2 cores beside torch's OpenMP pool they made a
        round 2-2.5x slower at 2 torch threads (issue 38)."""
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # no pool; and never spin
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        opts.log_severity_level = 3  # errors only
        return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])

    def session(self, part: str = "net"):
        """The part's session (any thread count: each runs on the calling thread, ``_session``)."""
        for (name, _), sess in self._sessions.items():
            if name == part:
                return sess
        sess = self._sessions[part, 1] = self._session(self._bytes[part], 1)
        return sess

    def encode(self, feats, memo: dict | None = None):
        """``TrajectoryDiT.encode`` of one scene (batch 1) with the network on ONNX Runtime."""
        enc = self.model.encoder
        (_, na, nl), *chunks = enc.chunk_plan(feats)  # batch 1: no chunks
        a, la, ro, mask = enc.inputs(feats, na, nl, memo)
        feed = {"a": a, "la": la, "ro": ro, "mask": mask}
        out = self.session("encoder").run(None, {k: np.ascontiguousarray(v.numpy()) for k, v in feed.items()})
        tokens, agent_tokens, k0, v0, k1, v1 = (torch.from_numpy(x) for x in out)
        return EncodedContext(tokens=tokens, mask=mask, agent_tokens=agent_tokens, kv=((k0, v0), (k1, v1)))

    def _step(self, schedule, h: torch.Tensor) -> tuple:
        """(c_in, c_skip, c_out as (1, 1, 1, 1), the (20, C) adaLN modulations) of diffusion time h, computed once
        per (schedule, time) by the torch model, as its ``denoise`` does, and kept while this graph lives (a
        change of the weights builds a new GraphDenoiser): every step after the first tick is a lookup."""
        key = (schedule, float(h.view(-1)[0]))
        hit = self._steps.get(key)
        if hit is None:
            c_in, c_skip, c_out, c_noise = self.model._precondition(schedule, h[:1])
            mods = self.model._conditioning(c_noise)  # per block 9 chunks, then the final layer's 2
            flat = torch.cat([t.reshape(1, -1) for chunks in mods for t in chunks]).numpy()  # (20, C)
            if len(self._steps) >= 1024:
                self._steps.clear()
            hit = self._steps[key] = (*(c.view(-1, 1, 1, 1) for c in (c_in, c_skip, c_out)), flat)
        return hit

    def stage(self, ctx, tok_in: torch.Tensor, schedule):
        """``denoise(x, h)`` -> the x0 estimate (B, A, T, D) of ``TrajectoryDiT.denoise`` for the noisy state x
        (B, A, T, D) at diffusion time h (B,), one time for the batch (the samplers' ``torch.full``), over
        context ``ctx`` (EncodedContext, one scene) and tok_in (B|1, n, C); the stage's constant inputs are
        laid out once."""
        sess = self.session()
        const = {
            "tok_in": tok_in, "ctx_mask": ctx.mask,
            "k0": ctx.kv[0][0], "v0": ctx.kv[0][1], "k1": ctx.kv[1][0], "v1": ctx.kv[1][1],
        }  # fmt: skip
        feed = {k: np.ascontiguousarray(v.numpy()) for k, v in const.items()}

        def denoise(x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
            c_in, c_skip, c_out, feed["mods"] = self._step(schedule, h)
            feed["x"] = (c_in * x).numpy()  # contiguous: a fresh product
            out = torch.from_numpy(sess.run(None, feed)[0])  # F (B, A, T, D)
            return c_skip * x + c_out * out if schedule.skip else out

        return denoise
