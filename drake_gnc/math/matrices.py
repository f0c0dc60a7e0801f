"""Small dense matrix products written as loops for numba: it would hand `@` to BLAS, whose
call costs more than a 3 x 3 or 12 x 12 product.
"""

from __future__ import annotations

import functools

import numba
import numpy as np

njit = functools.partial(numba.njit, cache=True)


# Products written as loops: numba would hand @ to BLAS, whose call costs more than these
# 12 x 12 products.
@njit
def mm(A, B):
    """A B."""
    out = np.zeros((A.shape[0], B.shape[1]))
    for i in range(A.shape[0]):
        for k in range(A.shape[1]):
            a = A[i, k]
            if a != 0.0:
                for j in range(B.shape[1]):
                    out[i, j] += a * B[k, j]
    return out


@njit
def mat_t_mat(A, B):
    """A^T B for 3x3 matrices, summed in index order."""
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            for k in range(3):
                out[i, j] += A[k, i] * B[k, j]
    return out
