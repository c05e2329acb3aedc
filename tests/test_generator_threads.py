"""The generator's calls run torch on one thread (core.generator.one_thread, issue 38): the caller's thread count
comes back afterwards, also after an error, and the samples are the same at every thread count."""

from __future__ import annotations

import pytest
import torch

from core.generator import Generator, NonFiniteOutputError, one_thread


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _round(gen, feats, seed=5):
    g = torch.Generator().manual_seed(seed)
    ctx = gen.encode(feats)
    anchors = gen.sample_shared(ctx, 3, 40, 10, generator=g)
    return anchors, gen.sample_full(ctx, anchors, 3, 40, 10, generator=g)


def test_one_thread_inside_and_the_count_restored_after_nesting(two_threads):
    with one_thread():
        assert torch.get_num_threads() == 1
        with one_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 1  # the outer call is still in progress
    assert torch.get_num_threads() == 2


def test_samples_at_two_threads_are_those_at_one_bitwise(merge_generator, two_threads):
    gen, feats = merge_generator
    a2, b2 = _round(gen, feats)
    assert torch.get_num_threads() == 2
    torch.set_num_threads(1)
    a1, b1 = _round(gen, feats)
    assert torch.equal(a1, a2) and torch.equal(b1, b2)


def test_the_thread_count_comes_back_after_an_error(merge_generator, two_threads):
    gen, feats = merge_generator
    fresh = Generator(Generator.load().shared, gen.full, gen.schedule)
    with torch.no_grad():
        fresh.shared.final.linear.bias.fill_(float("nan"))
    with pytest.raises(NonFiniteOutputError):
        fresh.sample_shared(fresh.encode(feats), 3, 40, 10, generator=torch.Generator().manual_seed(0))
    assert torch.get_num_threads() == 2
