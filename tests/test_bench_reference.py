"""The speed yardstick of bench/bench_reference.py: the published Diffusion Planner layout."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from dp_reference import build, one_sample  # noqa: E402


def test_reference_has_the_published_size_and_samples_with_the_current_state_imposed():
    model = build()
    assert 5.8e6 < model.num_params() < 6.3e6  # "6 M parameters" (issue 4)
    assert model.cfg.context_tokens == 107
    inp = model.inputs(1, torch.Generator().manual_seed(0))
    assert model.encode(inp).shape == (1, 107, 192)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(1, 11, 81, 4, generator=torch.Generator().manual_seed(1))
    out = one_sample(model, inp, g)
    assert out.shape == (1, 11, 81, 4) and torch.isfinite(out).all()
    torch.testing.assert_close(out[:, :, 0], x[:, :, 0])  # frame 0 (now) is re-imposed after every step
    assert not torch.allclose(out[:, :, 1:], x[:, :, 1:])
