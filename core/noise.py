"""Torch's CPU ``randn`` stream, reproduced bit for bit without importing torch.

A planner that only needs diffusion noise should not pay torch's 1.1-1.5 s import. ``Noise(seed)``
yields the same float32 values, call after call, as ``torch.randn(shape, generator=g)`` with
``g = torch.Generator().manual_seed(seed)`` on the CPU.

How torch makes them (float32, numel >= 16, contiguous; its AVX2 kernel):

* The generator is MT19937 seeded by the reference ``init_genrand`` with the seed's low 32 bits; its
  words are the reference ``genrand_int32``'s (``_words``; numpy's ``MT19937`` gives the same, a test checks).
* Every value first becomes a uniform ``(word & 0xFFFFFF) * 2**-24``. Each full block of 16 is then
  turned into normals by Box-Muller, lane j paired with lane j + 8: ``u1 = 1 - d[j]``,
  ``u2 = d[j + 8]``, ``r = sqrt(-2 log u1)``, ``t = 2 pi u2``, ``d[j] = r cos t``,
  ``d[j + 8] = r sin t``. When numel % 16 != 0, 16 fresh uniforms overwrite the last 16 slots
  and get the same transform. A final ``* std + mean`` (1 and 0) maps -0.0 to +0.0.
* ``log`` and ``sincos`` are not libm's: they are Cephes' single-precision polynomials and range
  reductions as written for 8 float32 lanes in ``avx_mathfun.h`` (the AVX port of sse_mathfun),
  which PyTorch carries in ``aten/src/ATen/native/cpu``. Torch's build compiles them with FMA
  contraction, so most ``a * b + c`` steps round once; below, each such step is an explicit
  ``_fma`` (the CPU's fused multiply-add) and every other step a plain float32 operation. No
  fastmath: numba then contracts nothing by itself.

numel < 16 takes torch's other, serial path (``at::normal_distribution<double>``): per pair, two
53-bit uniforms from two 32-bit words each (first word high), ``r = sqrt(-2 log1p(-u2))``,
``t = 2 pi u1``, return ``r cos t`` and keep ``r sin t`` in the generator for the next serial
draw. That path is implemented here too (libm through ``math``: the same glibc functions torch
calls), with the cache kept across calls exactly as torch keeps it; large draws leave it alone,
as in torch.

Caveat: torch picks its kernel by CPU capability. The large-draw path above is torch's AVX2
kernel (``torch.backends.cpu.get_cpu_capability() == "AVX2"``); builds dispatching to AVX512 or
the default kernel run a scalar libm Box-Muller instead, so torch itself gives other numbers
there. ``Noise`` gives the AVX2 stream on every machine.
"""

from __future__ import annotations

import math
import operator

import llvmlite.ir
import numba
import numpy as np
from numba import types
from numba.extending import intrinsic


def _bitcast(src, dst):
    """A compiled reinterpretation of a scalar's bits (numba has no scalar ``view``)."""

    @intrinsic
    def cast(typingctx, x):
        if x != src:
            return None

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], context.get_value_type(dst))

        return dst(src), codegen

    return cast


_f32_bits = _bitcast(types.float32, types.int32)
_f32_from_bits = _bitcast(types.int32, types.float32)

_F = np.float32
# Cephes single-precision constants, rounded to float32 as the C source's float literals are.
_SQRTHF = _F(0.707106781186547524)
# log's polynomial, highest power first
_LOG_P0, _LOG_P1, _LOG_P2, _LOG_P3, _LOG_P4, _LOG_P5, _LOG_P6, _LOG_P7, _LOG_P8 = np.array(
    [7.0376836292e-2, -1.1514610310e-1, 1.1676998740e-1, -1.2420140846e-1, 1.4249322787e-1]
    + [-1.6668057665e-1, 2.0000714765e-1, -2.4999993993e-1, 3.3333331174e-1],
    np.float32,
)
_LOG_Q1 = _F(-2.12194440e-4)
_LOG_Q2 = _F(0.693359375)
_DP1 = _F(-0.78515625)  # -pi/4 split in three so that j * pi/4 subtracts almost exactly
_DP2 = _F(-2.4187564849853515625e-4)
_DP3 = _F(-3.77489497744594108e-8)
_SIN_P0, _SIN_P1, _SIN_P2 = _F(-1.9515295891e-4), _F(8.3321608736e-3), _F(-1.6666654611e-1)
_COS_P0, _COS_P1, _COS_P2 = _F(2.443315711809948e-5), _F(-1.388731625493765e-3), _F(4.166664568298827e-2)
_FOPI = _F(1.27323954473516)  # 4 / pi
_TWO_PI = _F(2.0 * np.pi)
_U24 = _F(2.0**-24)
_M24 = np.uint32(0xFFFFFF)


@intrinsic
def _fma(typingctx, a, b, c):
    """fma(a, b, c) of three float32: a * b + c rounded once (IEEE fusedMultiplyAdd, LLVM's ``llvm.fma``), what
    torch's build compiled its fused steps to: one instruction where the CPU has FMA (AVX2 machines do), the
    exact libm ``fmaf`` otherwise. Nothing else is contracted: numba compiles without fastmath."""
    if not (a == b == c == types.float32):
        return None

    def codegen(context, builder, signature, args):
        f32 = context.get_value_type(types.float32)
        fn = builder.module.declare_intrinsic("llvm.fma", [f32], llvmlite.ir.FunctionType(f32, [f32, f32, f32]))
        return builder.call(fn, args)

    return types.float32(types.float32, types.float32, types.float32), codegen


@numba.njit(cache=True)
def _fma32(a, b, c):
    """``_fma`` on its own (for tests)."""
    return _fma(a, b, c)


@numba.njit(cache=True, inline="always")
def _log(x):
    """Cephes logf for x in [2**-24, 1] (so no zero, negative or subnormal input handling)."""
    bits = _f32_bits(x)
    e = np.float32((bits >> 23) - 0x7F) + np.float32(1.0)
    m = _f32_from_bits(np.int32((bits & 0x007FFFFF) | 0x3F000000))  # mantissa in [0.5, 1)
    # Below sqrt(1/2) use 2m - 1 with e - 1, so the polynomial's argument stays in (-0.29, 0.41).
    # Selects rather than branches, so that the pair loop vectorises.
    small = m < _SQRTHF
    x = (m - np.float32(1.0)) + (m if small else np.float32(0.0))
    e = e - (np.float32(1.0) if small else np.float32(0.0))
    z = x * x
    y = _fma(_LOG_P0, x, _LOG_P1)
    y = _fma(y, x, _LOG_P2)
    y = _fma(y, x, _LOG_P3)
    y = _fma(y, x, _LOG_P4)
    y = _fma(y, x, _LOG_P5)
    y = _fma(y, x, _LOG_P6)
    y = _fma(y, x, _LOG_P7)
    y = _fma(y, x, _LOG_P8)
    y = y * x
    y = _fma(y, z, e * _LOG_Q1)  # torch's build fused y * z, not e * q1, into this add
    # Fused in torch too, but z * -0.5 and e * q2 (|e| <= 24, q2 = 355/512) are exact in float32,
    # so a plain multiply and add round the same way as the fma.
    y = y + z * np.float32(-0.5)
    x = x + y
    return x + e * _LOG_Q2


@numba.njit(cache=True, inline="always")
def _sincos(x):
    """Cephes sinf and cosf together for x in [0, 2 pi): returns (sin, cos)."""
    j = np.int32(x * _FOPI)  # truncation, as the vector float->int conversion does
    j = np.int32((j + 1) & ~1)  # the nearest even octant, so |x - j pi/4| <= pi/4
    y = np.float32(j)
    # x - y pi/4 in three fmas; y <= 8 and DP1, DP2 have 8 and 11 significant bits, so the first
    # two products are exact and need no fma.
    x = x + y * _DP1
    x = x + y * _DP2
    x = _fma(y, _DP3, x)
    z = x * x
    c = _fma(_COS_P0, z, _COS_P1)
    c = _fma(c, z, _COS_P2)
    c = c * z
    c = _fma(c, z, -(z * np.float32(0.5)))
    c = c + np.float32(1.0)
    s = _fma(_SIN_P0, z, _SIN_P1)
    s = _fma(s, z, _SIN_P2)
    s = s * z
    s = _fma(s, x, x)
    swap = (j & 2) != 0  # octants 2 and 6: the two polynomials trade places
    sv = c if swap else s
    cv = s if swap else c
    # Signs by flipping bit 31, as the vector code does: sin negative from octant 4 on,
    # cos negative in octants 2..5 (bit 2 of j - 2 clear).
    s = _f32_from_bits(np.int32(_f32_bits(sv) ^ ((j & 4) << 29)))
    c = _f32_from_bits(np.int32(_f32_bits(cv) ^ ((~(j - 2) & 4) << 29)))
    return s, c


@numba.njit(cache=True, inline="always")
def _pair(w1, w2):
    """Box-Muller on two MT19937 words: (r cos t, r sin t)."""
    u1 = np.float32(1.0) - np.float32(np.int32(w1 & _M24)) * _U24
    u2 = np.float32(np.int32(w2 & _M24)) * _U24
    lg = _log(u1)
    r = np.sqrt(np.float32(-2.0) * lg)
    s, c = _sincos(_TWO_PI * u2)
    # + 0.0 is torch's "* std + mean" with std 1, mean 0: exact, but -0.0 becomes +0.0.
    return r * c + np.float32(0.0), r * s + np.float32(0.0)


@numba.njit(cache=True)
def _randn_kernel(words, out):
    """words: n (+ 16 when n % 16) MT19937 outputs; out: n float32 normals, torch's order.

    The pairs (lane j with lane j + 8 of each 16-block, the extra tail block last) are gathered into
    contiguous arrays first, so that the transform is one long branch-free loop that LLVM vectorises (an
    inner loop of 8 is too short for it); the results are then scattered back."""
    n = out.size
    nb = n // 16
    tail = n % 16 != 0
    m = 8 * (nb + tail)
    w1 = np.empty(m, np.uint32)
    w2 = np.empty(m, np.uint32)
    for b in range(nb):
        for j in range(8):
            w1[8 * b + j] = words[16 * b + j]
            w2[8 * b + j] = words[16 * b + 8 + j]
    if tail:  # torch draws the tail block's 16 uniforms after the n
        for j in range(8):
            w1[8 * nb + j] = words[n + j]
            w2[8 * nb + j] = words[n + 8 + j]
    c = np.empty(m, np.float32)
    s = np.empty(m, np.float32)
    for k in range(m):
        c[k], s[k] = _pair(w1[k], w2[k])
    for b in range(nb):
        for j in range(8):
            out[16 * b + j] = c[8 * b + j]
            out[16 * b + 8 + j] = s[8 * b + j]
    if tail:  # the tail block overwrites the last 16 slots
        for j in range(8):
            out[n - 16 + j] = c[8 * nb + j]
            out[n - 8 + j] = s[8 * nb + j]


@numba.njit(cache=True)
def _init_genrand(seed):
    """The 624-word MT19937 state of the reference ``init_genrand(seed)``."""
    key = np.empty(624, np.uint32)
    key[0] = seed
    for i in range(1, 624):
        prev = np.uint64(key[i - 1])
        key[i] = np.uint32(
            (np.uint64(1812433253) * (prev ^ (prev >> np.uint64(30))) + np.uint64(i)) & np.uint64(0xFFFFFFFF)
        )
    return key


@numba.njit(cache=True)
def _words(key, pos, m):
    """The next m 32-bit outputs of the MT19937 state ``key`` (624,) at position ``pos[0]`` (both advanced in place):
    the reference genrand_int32 (numpy's MT19937 gives the same words), compiled into the draw so that a round's
    ~200k words need no numpy uint64 array."""
    out = np.empty(m, np.uint32)
    p = pos[0]
    for i in range(m):
        if p >= 624:  # twist
            for k in range(624):
                y = (key[k] & np.uint32(0x80000000)) | (key[(k + 1) % 624] & np.uint32(0x7FFFFFFF))
                v = key[(k + 397) % 624] ^ (y >> np.uint32(1))
                if y & np.uint32(1):
                    v ^= np.uint32(0x9908B0DF)
                key[k] = v
            p = 0
        y = key[p]
        p += 1
        y ^= y >> np.uint32(11)
        y ^= (y << np.uint32(7)) & np.uint32(0x9D2C5680)
        y ^= (y << np.uint32(15)) & np.uint32(0xEFC60000)
        y ^= y >> np.uint32(18)
        out[i] = y
    pos[0] = p
    return out


class Noise:
    """The random stream of ``torch.Generator().manual_seed(seed)`` on the CPU, without torch.

    ``randn(shape)`` equals ``torch.randn(shape, generator=g)`` bit for bit, and successive calls
    continue the stream as successive torch calls on one generator do. Any numel is supported:
    >= 16 through the compiled Box-Muller kernel of torch's AVX2 path, 1..15 through torch's
    serial double-precision path (with its cached second value), 0 draws nothing.
    """

    def __init__(self, seed: int):
        seed = operator.index(seed)
        # init_genrand on the low 32 bits, as torch's mt19937 does; the first draw twists (pos 624)
        self._key = _init_genrand(seed & 0xFFFFFFFF)
        self._pos = np.array([624], np.int64)
        self._cached: float | None = None  # torch's next_double_normal_sample

    def randn(self, shape) -> np.ndarray:
        shape = (operator.index(shape),) if np.ndim(shape) == 0 else tuple(operator.index(d) for d in shape)
        n = math.prod(shape)
        if any(d < 0 for d in shape):
            raise ValueError(f"negative dimension in shape {shape}")
        if n >= 16:
            out = np.empty(n, np.float32)
            _randn_kernel(_words(self._key, self._pos, n + (16 if n % 16 else 0)), out)
        else:
            out = np.array([self._serial_normal() for _ in range(n)], np.float32)
        return out.reshape(shape)

    def _serial_normal(self) -> float:
        """One value of torch's ``at::normal_distribution<double>`` (mean 0, std 1)."""
        if self._cached is not None:
            v, self._cached = self._cached, None
            return v + 0.0
        w = _words(self._key, self._pos, 4)
        u1 = (int(w[0]) << 32 | int(w[1])) % (1 << 53) * 2.0**-53
        u2 = (int(w[2]) << 32 | int(w[3])) % (1 << 53) * 2.0**-53
        r = math.sqrt(-2.0 * math.log1p(-u2))
        theta = 2.0 * math.pi * u1
        self._cached = r * math.sin(theta)
        return r * math.cos(theta) + 0.0  # + mean 0: -0.0 -> +0.0
