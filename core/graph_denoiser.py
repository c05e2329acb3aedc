"""The denoiser's network as one ONNX Runtime graph per model (issue 38: the tick is overhead-bound).

At inference the torch path dispatches ~150 tensor ops per denoising step from Python; here one step's network
(input projection, the DiT blocks, the final layer) is one exported graph that ONNX Runtime runs in a single
call. The sampler, the known-frames hook, guidance, callbacks and the solver's updates stay in torch, so they,
and the generator's random stream, are untouched. What depends on the diffusion time only, the adaLN
modulations, comes from the torch model's cached ``_conditioning`` (computed once per time, up front); the
cross-attention keys / values are the context's, computed once a tick (``TrajectoryDiT.encode``).

ONNX Runtime sums in another order than torch's kernels: a step's output agrees to ~1e-6, a stage's samples
within 1e-5, not bitwise (tests/test_graph_denoiser.py). The torch path stays the reference: it runs where
onnxruntime is missing, on CUDA, for batches of several scenes, with ``core.model.FAST_INFERENCE = False`` or
``GRAPH = False``, and for gradients.

The graph is exported from the loaded (safetensors) weights and kept in a cache folder under a key that hashes
the weights, this code and the library versions; a cache file is ONNX (protobuf: data, never code), written
atomically, and one that does not load is exported again.
"""

from __future__ import annotations

import hashlib
import io
import os
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from . import model as model_module
from .atomic import atomic_write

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


def _example(model) -> tuple[torch.Tensor, ...]:
    cfg = model.cfg
    A, T, D, C = cfg.features.num_agents, cfg.horizon, cfg.features.state_dim, cfg.d_model
    kv = (torch.zeros(1, cfg.heads, 7, C // cfg.heads) for _ in range(4))
    return (torch.zeros(2, A, T, D), torch.zeros(2, 3, C), torch.zeros(20, C), *kv, torch.ones(1, 7, dtype=torch.bool))


class ExportError(RuntimeError):
    """The graph could not be exported here (the onnx package missing, an exporter failure)."""


def export(model) -> bytes:
    """The ONNX model of ``_Net(model)``, dynamic in batch, agents and context tokens; ExportError if it fails."""
    if len(model.blocks) != 2:
        raise ValueError(f"the graph is written for 2 DiT blocks, the model has {len(model.blocks)}")
    buf = io.BytesIO()
    fast = model_module.FAST_INFERENCE
    model_module.FAST_INFERENCE = True  # the inference shortcuts (the tanh GELU as a sigmoid) in the graph
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer warnings
            torch.onnx.export(
                _Net(model), _example(model), buf, dynamo=False, input_names=list(_INPUTS), output_names=["out"],
                dynamic_axes=_DYNAMIC, opset_version=17,
            )  # fmt: skip
    except Exception as err:  # torch.onnx raises several unrelated types
        raise ExportError(f"denoiser graph export failed ({type(err).__name__}: {err})") from err
    finally:
        model_module.FAST_INFERENCE = fast
    return buf.getvalue()


def cache_key(model) -> str:
    """sha256 over the weights, the code the graph is traced from and the library versions."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    h.update(repr(model.cfg).encode())
    for file in (Path(__file__), Path(model_module.__file__)):
        h.update(file.read_bytes())
    h.update(f"{torch.__version__} {ort.__version__ if ort else None}".encode())
    return h.hexdigest()[:24]


def weights_state(model) -> tuple:
    """Which parameter tensors ``model`` has and their in-place versions: a graph is stale once this changes."""
    return tuple((id(p), p._version) for p in model.parameters())


class GraphDenoiser:
    """One model's exported network and its ONNX Runtime sessions (one per torch thread count)."""

    def __init__(self, model, cache_dir: Path | None = None):
        """cache_dir: where the exported graph is kept (None: ``CACHE_DIR``)."""
        self.model = model
        self.weights = weights_state(model)  # the parameters the graph was exported from
        self._sessions: dict[int, object] = {}  # per torch thread count
        self._bytes = self._load(CACHE_DIR if cache_dir is None else cache_dir)
        self._steps: dict[tuple, tuple] = {}  # (schedule, time) -> coefficients and modulations

    def _load(self, cache_dir: Path) -> bytes:
        """The graph from the cache, or exported (and cached) where there is none or it does not load."""
        file = cache_dir / f"{cache_key(self.model)}.onnx"
        if file.is_file():
            data = file.read_bytes()
            try:
                self._sessions[torch.get_num_threads()] = self._session(data, torch.get_num_threads())
                return data
            except Exception:  # onnxruntime's errors have no common base: a damaged file is exported again
                pass
        data = export(self.model)
        try:
            file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(file, data)
        except OSError:  # a read-only cache: exported on every load
            pass
        return data

    @staticmethod
    def _session(data: bytes, threads: int):
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3  # errors only
        return ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])

    def session(self):
        """The session for torch's current thread count (ONNX Runtime's pool is fixed when it is made)."""
        n = torch.get_num_threads()
        sess = self._sessions.get(n)
        if sess is None:
            sess = self._sessions[n] = self._session(self._bytes, n)
        return sess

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
