"""bench/bench_reference.py's operator profile (``--ops``): node counts and MatMul FLOPs against a hand-built graph."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_reference", ROOT / "bench" / "bench_reference.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_reference", module)  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _graph() -> bytes:
    """y = x @ w + b, then z = y @ v: x (B, 5, 7), w (7, 4), v (4, 3)."""
    rng = np.random.default_rng(0)
    inits = [
        numpy_helper.from_array(rng.standard_normal(shape).astype(np.float32), name)
        for name, shape in (("w", (7, 4)), ("b", (4,)), ("v", (4, 3)))
    ]
    nodes = [
        helper.make_node("MatMul", ["x", "w"], ["xw"]),
        helper.make_node("Add", ["xw", "b"], ["y"]),
        helper.make_node("MatMul", ["y", "v"], ["z"]),
    ]
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["B", 5, 7])
    z = helper.make_tensor_value_info("z", TensorProto.FLOAT, ["B", 5, 3])
    graph = helper.make_graph(nodes, "g", [x], [z], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def test_graph_ops_counts_nodes_and_matmul_flops_per_round():
    bench = _bench()
    graph = _graph()
    # a "round" of two calls of the same graph at batch 2 and 3
    calls = [(None, {"x": np.ones((b, 5, 7), np.float32)}, graph) for b in (2, 3)]
    prof = bench.graph_ops(calls, reps=3)
    assert prof["ops"]["MatMul"][1] == 4 and prof["ops"]["Add"][1] == 2  # nodes per round
    assert set(prof["ops"]) == {"MatMul", "Add"}
    # per call: 2 * (B * 5 * 7) * 4 + 2 * (B * 5 * 4) * 3, at B = 2 and 3
    assert prof["matmul_flops"] == pytest.approx(sum(2 * b * 5 * 7 * 4 + 2 * b * 5 * 4 * 3 for b in (2, 3)))
    assert all(t > 0 for t, _ in prof["ops"].values())


def test_matmul_rate_is_a_positive_rate():
    rate = _bench().matmul_rate(n=64, reps=2)
    assert 0.01 < rate < 1e5  # GFLOP/s
