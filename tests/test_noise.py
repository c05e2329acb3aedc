"""core.noise reproduces torch.randn's CPU stream bit for bit, without importing torch."""

from __future__ import annotations

import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch

from core.noise import Noise, _fma32

ROOT = Path(__file__).resolve().parents[1]
SEEDS = [0, 1, 12345, 2**32 + 7, 100_003 * 5 + 17, -1]

# Torch runs its AVX2 Box-Muller kernel (what Noise reproduces) only when it dispatches to AVX2;
# its AVX512 and default builds use a scalar libm variant with other numbers.
avx2 = pytest.mark.skipif(
    torch.backends.cpu.get_cpu_capability() != "AVX2",
    reason=f"torch dispatches to {torch.backends.cpu.get_cpu_capability()}, not its AVX2 randn kernel",
)


def _torch_randn(g, shape):
    return torch.randn(shape, generator=g).numpy()


def _assert_bitwise(ours, ref):
    assert ours.dtype == np.float32 and ours.shape == ref.shape
    mismatch = np.flatnonzero(ours.view(np.uint32).ravel() != ref.view(np.uint32).ravel())
    assert mismatch.size == 0, f"{mismatch.size} of {ref.size} values differ, first at {mismatch[:5]}"


@avx2
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("shape", [(9, 11, 80, 4), (9, 11, 40, 4), (16,), (48,), (17,), (31,), (3, 5, 7), (1001,)])
def test_matches_torch(seed, shape):
    _assert_bitwise(Noise(seed).randn(shape), _torch_randn(torch.Generator().manual_seed(seed), shape))


@pytest.mark.parametrize("seed", SEEDS)
def test_small_numel_serial_path(seed):
    """numel < 16 is torch's serial double-precision path; each size from a fresh seed."""
    for n in range(1, 16):
        _assert_bitwise(Noise(seed).randn((n,)), _torch_randn(torch.Generator().manual_seed(seed), (n,)))


@avx2
@pytest.mark.parametrize("seed", [0, 12345, 100_003 * 5 + 17])
def test_successive_draws_continue_the_stream(seed):
    """Mixed sizes on one generator; the odd small draws leave torch's cached normal behind."""
    shapes = [
        (9, 11, 80, 4),
        (5,),
        (40,),
        (3,),
        (1,),
        (17,),
        (0,),
        (),
        (2, 3),
        (16,),
        (1,),
        (9, 11, 40, 4),
        (7,),
        (1000,),
    ]
    ours, g = Noise(seed), torch.Generator().manual_seed(seed)
    for shape in shapes:
        _assert_bitwise(ours.randn(shape), _torch_randn(g, shape))


@avx2
def test_long_stream():
    """2M values (1M pairs), and u1 == 1 gives +0.0.

    Seed 34 draws a word with low 24 bits 0 at index 298484 (lane 4 of its block): u1 = 1,
    log 0, radius -0.0, which torch's "* std + mean" turns into +0.0 in both outputs.
    """
    seed, n = 34, 2_000_000 + 5  # n % 16 != 0: the tail block too
    ref = _torch_randn(torch.Generator().manual_seed(seed), (n,))
    ours = Noise(seed).randn(n)
    _assert_bitwise(ours, ref)
    assert ref.view(np.uint32)[298484] == 0 and ref.view(np.uint32)[298492] == 0


def test_output_dtype_shape_and_errors():
    noise = Noise(3)
    for shape, want in [((9, 11, 80, 4), (9, 11, 80, 4)), (20, (20,)), ([2, 8], (2, 8)), ((), ()), ((0, 5), (0, 5))]:
        x = noise.randn(shape)
        assert x.dtype == np.float32 and x.shape == want and x.flags.c_contiguous
        assert np.isfinite(x).all()
    with pytest.raises(ValueError, match="negative"):
        noise.randn((4, -1))
    big = Noise(3).randn(1 << 16)
    assert abs(big.mean()) < 0.02 and abs(big.std() - 1) < 0.02


def test_words_are_numpys_mt19937():
    """The compiled twister against numpy's MT19937 seeded by RandomState: 3 twists' worth, in odd-sized draws."""
    from core.noise import _init_genrand, _words

    for seed in (0, 5489, 2**32 - 1):
        bits = np.random.MT19937()
        key = np.random.RandomState(seed).get_state(legacy=True)[1]  # init_genrand(seed), numpy's own
        bits.state = {"bit_generator": "MT19937", "state": {"key": key, "pos": 624}}
        key, pos = _init_genrand(seed), np.array([624], np.int64)
        ours = np.concatenate([_words(key, pos, m) for m in (1, 623, 700, 500)])
        assert np.array_equal(ours, bits.random_raw(len(ours)).astype(np.uint32))


def test_seed_uses_low_32_bits_like_torch():
    a, b = Noise(7).randn(64), Noise(7 + 2**32).randn(64)
    _assert_bitwise(a, b)
    assert not np.array_equal(a, Noise(8).randn(64))


def test_module_never_imports_torch():
    code = (
        "import sys, core.noise as m; m.Noise(1).randn((9, 4)); m.Noise(1).randn(3); assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)


# --- the float32 fma -------------------------------------------------------------------


def _fma_reference(a, b, c) -> np.float32:
    """fma in float32 from exact rationals: one rounding, to nearest, ties to even (normal range)."""
    x = Fraction(float(a)) * Fraction(float(b)) + Fraction(float(c))
    if x == 0:
        return np.float32(0.0)
    sign, x = (-1 if x < 0 else 1), abs(x)
    e = x.numerator.bit_length() - x.denominator.bit_length()
    if Fraction(2) ** e > x:
        e -= 1  # now 2**e <= x < 2**(e + 1)
    q = x / Fraction(2) ** (e - 23)  # in [2**23, 2**24)
    k, r = divmod(q.numerator, q.denominator)
    if 2 * r > q.denominator or (2 * r == q.denominator and k % 2):
        k += 1
    return np.float32(sign * k * 2.0 ** (e - 23))


def _naive(a, b, c) -> np.float32:
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


def _same(x, y) -> bool:
    return np.float32(x).view(np.uint32) == np.float32(y).view(np.uint32)


def test_fma_double_rounding_midpoint_by_hand():
    """a * b = 2**-24 (1 - 2**-46): the float64 sum rounds onto a float32 midpoint of c + 2**-24."""
    f = np.float32
    a, b = f(2.0**-24 * (1 + 2.0**-23)), f(1 - 2.0**-23)
    one_ulp, two_ulp = f(1 + 2.0**-23), f(1 + 2.0**-22)
    # c = 1 + ulp, exact sum just below the midpoint 1 + 1.5 ulp: rounds down to 1 + ulp,
    # but the float64 sum is the midpoint itself and ties to even go up to 1 + 2 ulp.
    assert _same(_naive(a, b, one_ulp), two_ulp)
    assert _same(_fma32(a, b, one_ulp), one_ulp)
    # c = 1 + ulp, product negated: exact sum just above the midpoint 1 + 0.5 ulp.
    assert _same(_naive(a, -b, one_ulp), f(1.0))
    assert _same(_fma32(a, -b, one_ulp), one_ulp)
    # Mirrored signs give mirrored results.
    assert _same(_fma32(-a, b, -one_ulp), -one_ulp)
    assert _same(_fma32(-a, -b, -one_ulp), -one_ulp)
    # An exact midpoint (no float64 error) stays a tie, to even.
    assert _same(_fma32(f(2.0**-24), f(1.0), f(1.0)), f(1.0))
    assert _same(_fma32(f(2.0**-24), f(1.0), one_ulp), two_ulp)
    for args in [(a, b, one_ulp), (a, -b, one_ulp), (f(2.0**-24), f(1.0), one_ulp)]:
        assert _same(_fma32(*args), _fma_reference(*args))


def test_fma_against_exact_rationals():
    """Near-midpoint cases (at every scale and sign) and plain random ones, against Fraction."""
    rng = np.random.default_rng(5)
    f = np.float32
    cases = []
    for _ in range(1500):
        c = f(rng.uniform(1, 2) * 2.0 ** rng.integers(-20, 20)) * f(rng.choice([-1, 1]))
        half_ulp = 2.0 ** (np.frexp(c)[1] - 25)
        k = int(rng.integers(1, 300))  # a * b = +-half_ulp (1 - k**2 2**-46): float64 ties, exact does not
        a, b = f(half_ulp * (1 + k * 2.0**-23)), f(rng.choice([-1, 1]) * (1 - k * 2.0**-23))
        cases.append((a, b, c))
    for _ in range(1500):
        a, b, c = (f(rng.standard_normal() * 2.0 ** rng.integers(-12, 12)) for _ in range(3))
        cases.append((a, b, c))
    naive_wrong = 0
    for a, b, c in cases:
        want = _fma_reference(a, b, c)
        assert _same(_fma32(a, b, c), want), (a, b, c)
        naive_wrong += not _same(_naive(a, b, c), want)
    assert naive_wrong > 300  # the near-midpoint cases do defeat the uncorrected emulation
