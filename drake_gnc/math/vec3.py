"""`Vec3`, a 3-vector value type for the compiled math (numba), and the small products
(`dot`, `mat_vec`) the stages' compiled code shares.

Why a type of our own: in numba's compiled code every numpy array, however small, is a heap
allocation, freed by reference counting. The control tick built 93 of them (4.9 of its
5.8 us). A `Vec3` is three floats that the compiler keeps in registers, with the operators
of a numpy vector, so the math still reads as numpy: `np.cross(b2_d, b3_d)`,
`(w_dot - n1 * u) * k`, `dot(u, w)`. Each operator does the IEEE operations, in the same
order, that numpy's elementwise expression does: a function moved from arrays to `Vec3`
gives the same numbers to the bit.

In compiled code: `vec3(x, y, z)`; `as_vec3(a)`: a Vec3 as it is, or the first three
elements of a 1-D array or a tuple; `v.x, v.y, v.z` and `v[i]`; `+`, `-` and unary `-`;
`*` and `/` by a scalar or elementwise by a Vec3; `np.cross(a, b)`; `dot(a, b)`;
`mat_vec(A, v)` (A a 3x3 array); `array[i] = v` (a row of a 2-D array) and
`array[a:b] = v`. A Vec3 meets an array only through `as_vec3` or an assignment: mixing
them in an operator is a typing error, not a silent allocation. A Vec3 returned to Python
is a numpy array (3,).
"""

from __future__ import annotations

import operator

import numpy as np
from numba import types
from numba.core import cgutils
from numba.extending import (
    box,
    intrinsic,
    make_attribute_wrapper,
    models,
    overload,
    register_model,
)


class Vec3Type(types.Type):
    def __init__(self):
        super().__init__(name="Vec3")


vec3_type = Vec3Type()


@register_model(Vec3Type)
class _Vec3Model(models.StructModel):
    def __init__(self, dmm, fe_type):
        members = [("x", types.float64), ("y", types.float64), ("z", types.float64)]
        super().__init__(dmm, fe_type, members)


for _name in ("x", "y", "z"):
    make_attribute_wrapper(Vec3Type, _name, _name)


@intrinsic
def vec3(typingctx, x, y, z):
    """The Vec3 (x, y, z), each a number (converted to float64)."""
    for a in (x, y, z):
        if not isinstance(a, (types.Float, types.Integer, types.Boolean)):
            return None

    def codegen(context, builder, signature, args):
        v = cgutils.create_struct_proxy(vec3_type)(context, builder)
        v.x, v.y, v.z = (
            context.cast(builder, a, t, types.float64)
            for a, t in zip(args, signature.args, strict=True)
        )
        return v._getvalue()

    return vec3_type(x, y, z), codegen


@box(Vec3Type)
def _box_vec3(typ, val, c):
    """To Python as a numpy array (3,): what the same function on arrays returns."""
    v = cgutils.create_struct_proxy(typ)(c.context, c.builder, value=val)
    floats = [c.pyapi.float_from_double(getattr(v, n)) for n in ("x", "y", "z")]
    packed = c.pyapi.tuple_pack(floats)
    make = c.pyapi.unserialize(c.pyapi.serialize_object(np.array))
    out = c.pyapi.call_function_objargs(make, [packed])
    for obj in (*floats, packed, make):
        c.pyapi.decref(obj)
    return out


def _vec(t):
    return isinstance(t, Vec3Type)


def _num(t):
    return isinstance(t, (types.Float, types.Integer))


def as_vec3(a):
    """A Vec3 as it is, or the first three elements of a 1-D array or a tuple (in Python:
    a numpy array of them)."""
    return np.array(a[:3], dtype=float)


@overload(as_vec3)
def _as_vec3(a):
    if _vec(a):
        return lambda a: a
    if (isinstance(a, types.Array) and a.ndim == 1) or isinstance(a, types.BaseTuple):
        return lambda a: vec3(a[0], a[1], a[2])
    return None


@overload(operator.add)
def _add(a, b):
    if _vec(a) and _vec(b):
        return lambda a, b: vec3(a.x + b.x, a.y + b.y, a.z + b.z)
    return None


@overload(operator.sub)
def _sub(a, b):
    if _vec(a) and _vec(b):
        return lambda a, b: vec3(a.x - b.x, a.y - b.y, a.z - b.z)
    return None


@overload(operator.neg)
def _neg(a):
    if _vec(a):
        return lambda a: vec3(-a.x, -a.y, -a.z)
    return None


@overload(operator.mul)
def _mul(a, b):
    if _vec(a) and _vec(b):
        return lambda a, b: vec3(a.x * b.x, a.y * b.y, a.z * b.z)
    if _num(a) and _vec(b):
        return lambda a, b: vec3(a * b.x, a * b.y, a * b.z)
    if _vec(a) and _num(b):
        return lambda a, b: vec3(a.x * b, a.y * b, a.z * b)
    return None


@overload(operator.truediv, jit_options={"error_model": "numpy"})
def _truediv(a, b):
    if _vec(a) and _vec(b):
        return lambda a, b: vec3(a.x / b.x, a.y / b.y, a.z / b.z)
    if _vec(a) and _num(b):
        return lambda a, b: vec3(a.x / b, a.y / b, a.z / b)
    return None


@overload(np.cross)
def _cross(a, b):
    # numpy's (and numba's) order of operations for 3-vectors.
    if _vec(a) and _vec(b):
        return lambda a, b: vec3(
            a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x
        )
    return None


@overload(operator.getitem)
def _getitem(v, i):
    if _vec(v) and isinstance(i, types.Integer):
        return lambda v, i: (v.x, v.y, v.z)[i]
    return None


@overload(len)
def _len(v):
    if _vec(v):
        return lambda v: 3
    return None


@overload(operator.setitem)
def _setitem(a, index, v):
    if not (_vec(v) and isinstance(a, types.Array)):
        return None
    if a.ndim == 2 and isinstance(index, types.Integer):

        def set_row(a, index, v):
            if a.shape[1] != 3:
                raise ValueError("a Vec3 goes into a row of 3")
            a[index, 0], a[index, 1], a[index, 2] = v.x, v.y, v.z

        return set_row
    if a.ndim == 1 and isinstance(index, types.SliceType):

        def set_slice(a, index, v):
            part = a[index]
            if len(part) != 3:
                raise ValueError("a Vec3 goes into a slice of 3")
            part[0], part[1], part[2] = v.x, v.y, v.z

        return set_slice
    return None


def dot(a, b):
    """a . b summed in index order (0.0 first), of two Vec3 or two 1-D arrays. (Small
    products are written out: numba would hand np.dot to BLAS, whose call costs far more
    than the product at this size, and sums in another order.)"""
    s = 0.0
    for i in range(len(a)):
        s += a[i] * b[i]
    return s


@overload(dot)
def _dot(a, b):
    if _vec(a) and _vec(b):
        return lambda a, b: 0.0 + a.x * b.x + a.y * b.y + a.z * b.z
    if isinstance(a, types.Array) and isinstance(b, types.Array):
        return dot  # its own loop, compiled
    return None


def mat_vec(A, x):
    """A x, each row summed in index order (0.0 first): a Vec3 for a 3x3 A and a Vec3 x,
    else an array."""
    return np.array([dot(row, x) for row in A])


@overload(mat_vec)
def _mat_vec(A, x):
    if not isinstance(A, types.Array) or A.ndim != 2:
        return None
    if _vec(x):

        def times_vec3(A, x):
            if A.shape[0] != 3 or A.shape[1] != 3:
                raise ValueError("a Vec3 is multiplied by a 3x3 matrix")
            return vec3(
                0.0 + A[0, 0] * x.x + A[0, 1] * x.y + A[0, 2] * x.z,
                0.0 + A[1, 0] * x.x + A[1, 1] * x.y + A[1, 2] * x.z,
                0.0 + A[2, 0] * x.x + A[2, 1] * x.y + A[2, 2] * x.z,
            )

        return times_vec3
    if isinstance(x, types.Array):

        def times_array(A, x):
            out = np.zeros(A.shape[0])
            for i in range(A.shape[0]):
                for j in range(A.shape[1]):
                    out[i] += A[i, j] * x[j]
            return out

        return times_array
    return None
