"""The generator's networks as ONNX Runtime graphs, two per model: the context encoder and one denoising step.

At inference the torch path dispatches ~150 tensor ops per denoising step from Python; here one step's network
(input projection, the DiT blocks, the final layer) is one graph that ONNX Runtime runs in a single call,
written node by node from the weights with ONNX Runtime's fused attention, GELU and modulated LayerNorm
(``_net_graph``), and the context encoder with its cross-attention key / value projections is one traced graph
(once a tick). Each session runs on the calling thread (``GraphDenoiser._session``). The sampler,
the known-frames hook, guidance, callbacks, the solver's updates and the encoder's input features stay in torch,
so they, and the generator's random stream, are untouched. What depends on the diffusion time only, c_in /
c_skip / c_out and the adaLN modulations of every block, is computed once per grid time by the torch model and
kept (``GraphDenoiser._step``): a step after the first tick looks them up.

ONNX Runtime sums in another order than torch's kernels: a step's output and the encoder's agree to ~1e-6, a
round's samples within 1e-5, not bitwise (tests/test_graph_denoiser.py). The torch path stays the reference: it
runs where onnxruntime (or the onnx exporter) is missing, on CUDA, for batches of several scenes, with
``core.model.FAST_INFERENCE = False``, ``GRAPH = False`` or COPLANNER_GRAPH=0, and for gradients.

The graphs are built from the loaded (safetensors) weights and kept in a cache folder under a key that hashes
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
from . import runtime
from .atomic import atomic_write
from .model import EncodedContext

try:  # optional: without it the torch path runs
    import onnxruntime as ort
except ImportError:  # pragma: no cover - where onnxruntime is not installed
    ort = None

# False (or COPLANNER_GRAPH=0 in the environment): the torch path everywhere (A/B timing, the tests' reference)
GRAPH = os.environ.get("COPLANNER_GRAPH", "1") != "0"
CACHE_DIR = runtime.CACHE_DIR  # ONNX files and core.runtime's files, named by key
CACHE_KEEP = 16  # weight sets whose graphs the cache keeps (~3.4 MB each); the least recently used go first


def _net_graph(model) -> bytes:
    """The ONNX model of one denoising step's network, written node by node from ``model``'s weights: what
    ``TrajectoryDiT.forward`` computes on one scene's context after its padding cut (the agent mask dropped, the
    cut is all valid), with the time's modulations passed in. ~85 nodes where the traced export had ~290 after
    ONNX Runtime's own fusions (its dynamic-shape arithmetic, the decomposed attention, one reshape per
    modulation): attention is ONNX Runtime's MultiHeadAttention, the tanh GELU its FastGelu, adaLN's
    ``modulate`` the LayerNormalization's scale and bias. A step is ~17-29 % faster (issue 38); the same function,
    sums in another order (tests/test_graph_denoiser.py).

    Inputs: x (B, A, T, D) the state scaled by c_in; tok_in (B|1, n, C) the input embedding's constant part
    (G_full: ``known_embedding``, G_shared: the agents' history tokens); mods (20 C,) per block the 9 adaLN
    chunks, then the final layer's 2, scales as 1 + scale, flat; k0, v0, k1, v1 (1, h, N, c) per block's
    cross-attention; ctx_mask (1, N) bool; pads (8,) int64 the Pad op's, zero but A - n after the agents.
    Outputs: out = F (B, A, T, D), zero on the A - n padding slots; total, its sum (a cheap finiteness check)."""
    from onnx import TensorProto, helper, numpy_helper  # lazy: onnx, only to build a graph (ImportError: ExportError)

    cfg = model.cfg
    T, D, C, H = cfg.horizon, cfg.features.state_dim, cfg.d_model, cfg.heads
    inits, nodes, names = [], [], set()

    def const(name, value, dtype=np.float32):
        if name not in names:
            names.add(name)
            v = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value
            inits.append(numpy_helper.from_array(np.ascontiguousarray(np.asarray(v, dtype=dtype)), name))
        return name

    def node(op, ins, outs=1, ms=False, **attrs):
        outs = [f"{op}_{len(nodes)}_{i}" for i in range(outs)] if isinstance(outs, int) else outs
        nodes.append(helper.make_node(op, ins, outs, domain="com.microsoft" if ms else None, **attrs))
        return outs[0] if len(outs) == 1 else outs

    def matmul(x, weight, name):  # x (..., in) @ weight.t(), the weight stored transposed (prepacked)
        return node("MatMul", [x, const(name + ".wT", weight.t())])

    def linear(x, lin, name):
        return node("Add", [matmul(x, lin.weight, name), const(name + ".b", lin.bias)])

    def i64(name, v):
        return const(name, v, np.int64)

    def norm(x, shift, scale1):  # modulate(LayerNorm(x), shift, scale1)
        return node("LayerNormalization", [x, scale1, shift], axis=-1, epsilon=1e-6)

    def gated(x, g, y):  # torch.addcmul(x, g, y)
        return node("Add", [x, node("Mul", [g, y])])

    mods = node("Split", ["mods", i64("split20", [C] * 20)], [f"mod{i}" for i in range(20)], axis=0)  # (C,) each
    n = node("Shape", ["tok_in"], start=1, end=2)
    xs = node("Slice", ["x", i64("zero", [0]), n, i64("one", [1])])  # (B, n, T, D)
    tok = matmul(node("Reshape", [xs, i64("flat", [0, 0, T * D])]), model.x_in.weight[:, : T * D], "x_in")
    if not cfg.conditional:  # G_full's known_embedding holds the bias
        tok = node("Add", [tok, const("x_in.b", model.x_in.bias)])
    tok = node("Add", [tok, "tok_in"])  # (B, n, C)
    shape_tok = node("Shape", [tok])
    ctx_mask = node("Cast", ["ctx_mask"], to=TensorProto.INT32)
    for j, blk in enumerate(model.blocks):
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = mods[9 * j : 9 * j + 9]
        at, cr = blk.attn, blk.cross
        qkv = matmul(norm(tok, s1, b1), torch.cat([at.q.weight, at.kv.weight]), f"b{j}.qkv")  # (B, n, 3 C)
        q, k, v = node("Split", [qkv, i64("split3", [C, C, C])], 3, axis=-1)
        bias = const(f"b{j}.qkv.b", torch.cat([at.q.bias, at.kv.bias]))
        y = node("MultiHeadAttention", [q, k, v, bias], ms=True, num_heads=H)  # across the agents of a sample
        tok = gated(tok, g1, linear(y, at.out, f"b{j}.attn.out"))
        q = node("Reshape", [linear(norm(tok, s2, b2), cr.q, f"b{j}.cross.q"), i64("fold", [1, -1, C])])
        y = node("MultiHeadAttention", [q, f"k{j}", f"v{j}", "", ctx_mask], ms=True, num_heads=H)  # (1, B n, C)
        y = node("Reshape", [y, shape_tok])  # one context for all samples: folded into the queries, as torch does
        tok = gated(tok, g2, linear(y, cr.out, f"b{j}.cross.out"))
        y = node("FastGelu", [matmul(norm(tok, s3, b3), blk.mlp.fc1.weight, f"b{j}.fc1"), const(f"b{j}.fc1.b", blk.mlp.fc1.bias)], ms=True)  # fmt: skip
        tok = gated(tok, g3, linear(y, blk.mlp.fc2, f"b{j}.fc2"))
    y = linear(norm(tok, mods[18], mods[19]), model.final.linear, "final")  # (B, n, T D)
    out = node("Pad", [node("Reshape", [y, i64("unflat", [0, 0, T, D])]), "pads"], ["out"])
    node("ReduceSum", [out], ["total"], keepdims=0)
    f32, c = TensorProto.FLOAT, C // H
    inputs = [
        helper.make_tensor_value_info("x", f32, ["B", "A", T, D]),
        helper.make_tensor_value_info("tok_in", f32, ["Bt", "n", C]),
        helper.make_tensor_value_info("mods", f32, [20 * C]),
        *(helper.make_tensor_value_info(name, f32, [1, H, "N", c]) for name in ("k0", "v0", "k1", "v1")),
        helper.make_tensor_value_info("ctx_mask", TensorProto.BOOL, [1, "N"]),
        helper.make_tensor_value_info("pads", TensorProto.INT64, [8]),
    ]
    outputs = [
        helper.make_tensor_value_info("out", f32, ["B", "A", T, D]),
        helper.make_tensor_value_info("total", f32, []),
    ]
    graph = helper.make_graph(nodes, "dit_step", inputs, outputs, inits)
    onnx_model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)]
    )
    onnx_model.ir_version = 8
    return onnx_model.SerializeToString()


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


def _example(model) -> tuple[torch.Tensor, ...]:
    """Inputs to trace the encoder with."""
    cfg = model.cfg
    A, R, enc = cfg.features.num_agents, cfg.features.num_route, model.encoder
    ins = (enc.agent_in.fc1.in_features, enc.lane_in.fc1.in_features, enc.route_in.fc1.in_features)
    mask = torch.ones(1, A + 1 + 5 + R, dtype=torch.bool)
    return torch.zeros(1, A + 1, ins[0]), torch.zeros(1, 5, ins[1]), torch.zeros(1, R, ins[2]), mask


_KV = ("k0", "v0", "k1", "v1")
# per part: the module, input names, output names, dynamic axes (agents, lanes, context tokens); "net" is written
# node by node (``_net_graph``)
_PARTS = {
    "net": None,
    "encoder": (
        _Encoder, ("a", "la", "ro", "mask"), ("tokens", "agent_tokens", *_KV),
        {"a": {1: "Na"}, "la": {1: "L"}, "mask": {1: "N"}, "tokens": {1: "N"}, **{k: {2: "N"} for k in _KV}},
    ),
}  # fmt: skip


class ExportError(RuntimeError):
    """The graph could not be exported here (the onnx package missing, an exporter failure)."""


def export(model, part: str = "net") -> bytes:
    """The ONNX model of one denoising step (part "net", ``_net_graph``) or of ``_Encoder(model)`` ("encoder"),
    dynamic in batch, agents, lanes and context tokens; ExportError if it fails."""
    if len(model.blocks) != 2:
        raise ValueError(f"the graph is written for 2 DiT blocks, the model has {len(model.blocks)}")
    if part == "net":
        try:
            return _net_graph(model)
        except ImportError as err:  # the onnx package is missing
            raise ExportError(f"net graph export failed ({type(err).__name__}: {err})") from err
    module, inputs, outputs, dynamic = _PARTS[part]
    buf = io.BytesIO()
    fast = model_module.FAST_INFERENCE
    model_module.FAST_INFERENCE = True  # the inference shortcuts (the tanh GELU as a sigmoid) in the graph
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer warnings
            torch.onnx.export(
                module(model), _example(model), buf, dynamo=False, input_names=list(inputs),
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


def is_checkpoint(model) -> bool:
    """Whether ``model``'s weights are still those of the checkpoint ``name_weights`` named them by."""
    named = _names.get(model)
    return named is not None and named[1] == weights_state(model)


def cache_key(model) -> str:
    """sha256 over the weights (their checkpoint digest where ``name_weights`` gave one and they are unchanged
    since, else their bytes), the code the graph is traced from and the library versions."""
    h = hashlib.sha256()
    if is_checkpoint(model):
        h.update(f"checkpoint sha256 {_names[model][0]}".encode())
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
    """Which parameter tensors ``model`` has and their in-place versions: a graph is stale once this changes (and
    ``cache_key`` trusts the checkpoint digest while it has not).

    Checked at every encode and stage, so it walks the modules' own dicts instead of ``model.parameters()``
    (~90 against ~210 us a call here, 4 calls a round): a parameter or submodule replaced (a new id) or changed
    in place (its ``_version``) shows, as with ``parameters()``."""
    state, stack = [], [model]
    while stack:
        module = stack.pop()
        stack.extend(m for m in module._modules.values() if m is not None)
        state.extend((id(p), p._version) for p in module._parameters.values() if p is not None)
    return tuple(state)


def _touch(file: Path) -> None:
    """Mark a cached graph as used (``prune`` keeps the most recently used)."""
    try:
        os.utime(file)
    except OSError:  # a read-only cache
        pass


def prune(folder: Path, keep: int = CACHE_KEEP) -> list[str]:
    """Delete the graphs of all but the ``keep`` most recently used weight sets in ``folder`` (every test model and
    every retrained checkpoint exports its own: without this the cache only grows). Returns the keys deleted."""
    try:
        files = [f for f in folder.iterdir() if f.suffix in (".onnx", ".npz") and "-" in f.name]
        used: dict[str, float] = {}
        for f in files:
            key = f.name.split("-", 1)[0]
            used[key] = max(used.get(key, 0.0), f.stat().st_mtime)
    except OSError:
        return []
    old = sorted(used, key=used.get, reverse=True)[keep:]
    for f in files:
        if f.name.split("-", 1)[0] in old:
            f.unlink(missing_ok=True)
    return old


class GraphDenoiser:
    """One model's exported encoder and step network, and their ONNX Runtime sessions."""

    def __init__(self, model, cache_dir: Path | None = None):
        """cache_dir: where the exported graphs are kept (None: ``CACHE_DIR``)."""
        self.model = model
        self.weights = weights_state(model)  # the parameters the graphs were exported from
        self._sessions: dict[tuple[str, int], object] = {}  # (part, torch thread count) -> session
        key = cache_key(model)
        folder = CACHE_DIR if cache_dir is None else cache_dir
        self._bytes = {part: self._load(folder / f"{key}-{part}.onnx", part) for part in _PARTS}
        self._steps: dict[tuple, tuple] = {}  # (schedule, time) -> coefficients and modulations

    def _load(self, file: Path, part: str) -> bytes:
        """The graph from the cache, or exported (and cached) where there is none or it does not load."""
        threads = torch.get_num_threads()
        try:
            data = file.read_bytes()
        except OSError:  # none yet (or pruned by another process a moment ago)
            data = None
        if data is not None:
            try:
                self._sessions[part, threads] = self._session(data, threads)
            except Exception:  # onnxruntime's errors have no common base: a damaged file is exported again
                pass
            else:
                _touch(file)
                return data
        data = export(self.model, part)
        try:
            file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(file, data)
        except OSError:  # a read-only cache: exported on every load
            pass
        else:
            prune(file.parent)
        return data

    @staticmethod
    def _session(data: bytes, threads: int):
        """A session on the calling thread only, whatever torch's thread count (``threads``, kept for the callers;
        ``core.runtime.ort_session``)."""
        return runtime.ort_session(data)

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
        """(c_in, c_skip, c_out as (1, 1, 1, 1), the (20 C,) adaLN modulations) of diffusion time h, computed once
        per (schedule, time) by the torch model, as its ``denoise`` does, and kept while this graph lives (a
        change of the weights builds a new GraphDenoiser): every step after the first tick is a lookup."""
        key = (schedule, float(h.view(-1)[0]))
        hit = self._steps.get(key)
        if hit is None:
            c_in, c_skip, c_out, c_noise = self.model._precondition(schedule, h[:1])
            mods = self.model._conditioning(c_noise)  # per block 9 chunks, then the final layer's 2
            flat = torch.cat([t.reshape(-1) for chunks in mods for t in chunks]).numpy()  # (20 C,)
            if len(self._steps) >= 1024:
                self._steps.clear()
            hit = self._steps[key] = (*(c.view(-1, 1, 1, 1) for c in (c_in, c_skip, c_out)), flat)
        return hit

    def stage(self, ctx, tok_in: torch.Tensor, schedule) -> Stage:
        """The stage's denoiser (``Stage``) over context ``ctx`` (EncodedContext, one scene) and tok_in (B|1, n, C);
        its constant inputs are laid out once."""
        const = {
            "tok_in": tok_in, "ctx_mask": ctx.mask,
            "k0": ctx.kv[0][0], "v0": ctx.kv[0][1], "k1": ctx.kv[1][0], "v1": ctx.kv[1][1],
        }  # fmt: skip
        return Stage(self, {k: np.ascontiguousarray(v.numpy()) for k, v in const.items()}, schedule)


class Stage:
    """``denoise(x, h)`` -> the x0 estimate (B, A, T, D) of ``TrajectoryDiT.denoise`` for the noisy state x
    (B, A, T, D) at diffusion time h (B,), one time for the batch (the samplers' ``torch.full``), on the graph.

    ``total``: the sum of ``out``, the last x0 returned (NaN and None where the schedule's skip makes x0 in torch),
    from the graph: a finite sum means every element of x0 is finite, so the sampler's check of every step
    (``core.generator``) reads one number instead of reducing the tensor, where the x0 it checks is ``out``; a
    non-finite sum (a NaN, an inf, or finite values whose sum overflows) sends it to the full check."""

    def __init__(self, graph: GraphDenoiser, feed: dict, schedule):
        self.graph, self.feed, self.schedule = graph, feed, schedule
        self.session = graph.session()
        self.total, self.out = float("nan"), None

    def __call__(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        feed = self.feed
        c_in, c_skip, c_out, feed["mods"] = self.graph._step(self.schedule, h)
        if "pads" not in feed:  # the agents' padding A - n, the same at every step
            feed["pads"] = np.array([0, 0, 0, 0, 0, x.shape[1] - feed["tok_in"].shape[1], 0, 0], dtype=np.int64)
        feed["x"] = (c_in * x).numpy()  # contiguous: a fresh product
        out, total = self.session.run(None, feed)
        out = torch.from_numpy(out)  # F (B, A, T, D)
        if self.schedule.skip:
            self.total, self.out = float("nan"), None
            return c_skip * x + c_out * out
        self.total, self.out = float(total), out
        return out
