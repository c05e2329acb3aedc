"""The generator's finiteness check (issue 38 made it a sum first): a sum that overflows on finite values is no
failure, one NaN anywhere is, counted over every element."""

from __future__ import annotations

import pytest
import torch

from core.generator import Generator, NonFiniteOutputError


@pytest.mark.parametrize("value, raises", [(3e38, False), (float("nan"), True), (float("inf"), True)])
def test_an_overflowing_sum_of_finite_values_passes_and_a_nan_does_not(merge_generator, monkeypatch, value, raises):
    gen, feats = merge_generator
    fresh = Generator(gen.shared, gen.full, gen.schedule)
    ctx = fresh.encode(feats)
    original = fresh.shared.denoise

    def big(*args, **kwargs):
        out = original(*args, **kwargs).clone()
        out[0, 0, :4, 0] = value  # 4 x 3e38 sum to inf in float32; each is finite
        return out

    monkeypatch.setattr(fresh.shared, "denoise", big)
    run = lambda: fresh.sample_shared(ctx, 2, 40, 1, generator=torch.Generator().manual_seed(0))  # noqa: E731
    if raises:
        with pytest.raises(NonFiniteOutputError, match="shared: 4 of .* elements of model output 1 are non-finite"):
            run()
    else:
        out = run()
        assert torch.isfinite(out).all() and not torch.isfinite(out.sum()) and out[0, 0, 0, 0] == value
