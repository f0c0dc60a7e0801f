"""vec3.Vec3 against numpy: every operator gives numpy's numbers to the bit, on random
vectors (the controller's flights depend on it), and a Vec3 never mixes with an array."""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from drake_gnc.math.vec3 import as_vec3, dot, mat_vec, vec3

finite = st.floats(-1e6, 1e6, allow_nan=False, width=64)
vectors = arrays(np.float64, 3, elements=finite)


def _expressions(u, v, k):
    """Each operator, the same text run on Vec3s (compiled) and on numpy arrays."""
    return (
        u + v,
        u - v,
        -u,
        u * v,
        k * u,
        u * k,
        u / v,
        u / k,
        np.cross(u, v),
        (u - k * v) * k + np.cross(u, v - u),
    )


_on_vec3 = numba.njit(_expressions)


@numba.njit
def _operators(a, b, k):
    return _on_vec3(as_vec3(a), as_vec3(b), k)


@settings(max_examples=200, deadline=None)
@given(vectors, vectors, finite)
def test_operators_match_numpy_to_the_bit(a, b, k):
    with np.errstate(all="ignore"):  # a zero divisor gives inf or nan in both
        got, want = _operators(a, b, k), _expressions(a, b, k)
    for g, w in zip(got, want, strict=True):
        assert isinstance(g, np.ndarray) and g.shape == (3,)
        np.testing.assert_array_equal(g, w)


@numba.njit
def _products(A, a, b):
    u, v = as_vec3(a), as_vec3(b)
    return dot(u, v), dot(a, b), mat_vec(A, u), mat_vec(A, a), u[0], u[1], u[2], len(u)


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (3, 3), elements=finite), vectors, vectors)
def test_products_and_indexing(A, a, b):
    d_vec, d_arr, Av, Aa, x, y, z, n = _products(A, a, b)
    # Summed in index order from 0.0, in numpy's own floats: the arrays' and the Vec3s'
    # products agree with each other and with that sum.
    want = 0.0 + a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    assert d_vec == d_arr == want
    rows = [0.0 + A[i, 0] * a[0] + A[i, 1] * a[1] + A[i, 2] * a[2] for i in range(3)]
    np.testing.assert_array_equal(Av, rows)
    np.testing.assert_array_equal(Aa, rows)
    assert (x, y, z, n) == (a[0], a[1], a[2], 3)
    np.testing.assert_allclose(Av, A @ a, rtol=1e-12, atol=1e-6)


@numba.njit
def _assign(a):
    out = np.zeros(7)
    out[2:5] = as_vec3(a)
    rows = np.zeros((2, 3))
    rows[1] = vec3(1, 2.5, True)  # numbers of any kind become float64
    return out, rows


def test_assignment_into_arrays():
    out, rows = _assign(np.array([4.0, 5.0, 6.0, 99.0]))  # as_vec3: the first three
    np.testing.assert_array_equal(out, [0, 0, 4, 5, 6, 0, 0])
    np.testing.assert_array_equal(rows, [[0, 0, 0], [1.0, 2.5, 1.0]])


@numba.njit
def _wrong_slice(a):
    out = np.zeros(5)
    out[0:2] = as_vec3(a)
    return out


@numba.njit
def _mixed(a):
    return as_vec3(a) + a


def test_misuse_is_an_error_not_a_silent_copy():
    with pytest.raises(ValueError, match="slice of 3"):
        _wrong_slice(np.ones(3))
    with pytest.raises(numba.core.errors.TypingError):
        _mixed(np.ones(3))
