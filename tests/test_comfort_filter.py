"""core.comfort's Savitzky-Golay operator, rebuilt in numpy, against scipy.signal.savgol_filter itself."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import savgol_filter

from core.comfort import _sg_matrix


@pytest.mark.parametrize("n", [5, 8, 15, 41, 81])
@pytest.mark.parametrize("poly,deriv", [(2, 0), (2, 1), (3, 0), (3, 2)])
def test_operator_equals_scipy_for_odd_and_even_windows(n, poly, deriv):
    rng = np.random.default_rng(n)
    x = rng.normal(size=(3, n))
    for w in range(poly + 1, n + 1):
        ref = savgol_filter(x, w, poly, deriv=deriv, delta=0.1, axis=-1, mode="interp")
        np.testing.assert_allclose(
            x @ _sg_matrix(n, w, poly, deriv, 0.1), ref, rtol=0, atol=1e-9 * (1 + np.abs(ref).max())
        )


def test_hand_computed_three_point_smoother():
    # window 3, order 1: inside, the mean of the three; at the ends ("interp"), the least-squares line through
    # the first / last three frames: y = t on (0, 1, 2); slope 1.5 through (1, 2, 4), 7/3 at its middle
    y = np.array([0.0, 1.0, 2.0, 4.0]) @ _sg_matrix(4, 3, 1, 0, 0.1)
    np.testing.assert_allclose(y, [0.0, 1.0, 7 / 3, 7 / 3 + 1.5], atol=1e-12)
    # its first derivative (dt = 0.1 s): the slopes / dt, the central difference inside
    dy = np.array([0.0, 1.0, 2.0, 4.0]) @ _sg_matrix(4, 3, 1, 1, 0.1)
    np.testing.assert_allclose(dy, [10.0, 10.0, 15.0, 15.0], atol=1e-9)
