"""Vectorisable float64 `sin`, `cos` and `atan2` (fdlibm's polynomials in jnp arithmetic).

XLA:CPU evaluates float64 `sin`, `cos` and `atan2` by scalar library calls; in a wide
vmapped sweep they took about 55 of the 85 ns of one vector-field evaluation. The same
functions written as range reduction plus fdlibm's minimax polynomials are plain
elementwise arithmetic, which XLA fuses and vectorises across lanes.

Accuracy: `sin`/`cos` use fdlibm's `__kernel_sin`/`__kernel_cos` after a three-part
Cody-Waite reduction by pi/2 (exact for |x| < 2^20 pi/2; the hopper's angles are a few
radians), `atan2` fdlibm's `atan` polynomial after reduction to |t| <= tan(pi/8); the
errors are about 1 ulp of `numpy` (checked in `tests/test_fastmath.py`). Each function has
a `jax.custom_jvp` with the exact derivative, so forward and reverse mode differentiate
the function, not the polynomial.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11  # next 33 bits
_PIO2_3 = 2.02226624879595063154e-21  # the rest

_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03,
      -1.98412698298579493134e-04, 2.75573137070700676789e-06,
      -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03,
      2.48015872894767294178e-05, -2.75573143513906633035e-07,
      2.08757232129817482790e-09, -1.13596475577881948265e-11)
_AT = (3.33333333333329318027e-01, -1.99999999998764832476e-01,
       1.42857142725034663711e-01, -1.11111104054623557880e-01,
       9.09088713343650656196e-02, -7.69187620504482999495e-02,
       6.66107313738753120669e-02, -5.83357013379057348645e-02,
       4.97687799461593236017e-02, -3.65315727442169155270e-02,
       1.62858201153657823623e-02)
_PI = 3.14159265358979311600e00
_PI_LO = 1.2246467991473531772e-16
_PIO2_HI = 1.57079632679489655800e00
_PIO2_LO = 6.12323399573676603587e-17
_PIO4_HI = 7.85398163397448278999e-01
_PIO4_LO = 3.06161699786838301793e-17
_TAN_PI8 = 0.41421356237309503  # tan(pi/8)


def _kernel_sin(r):
    z = r * r
    p = _S[1] + z * (_S[2] + z * (_S[3] + z * (_S[4] + z * _S[5])))
    return r + (z * r) * (_S[0] + z * p)


def _kernel_cos(r):
    z = r * r
    p = z * (_C[0] + z * (_C[1] + z * (_C[2] + z * (_C[3] + z * (_C[4] + z * _C[5])))))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + z * p)


def _sincos(x):
    x = jnp.asarray(x, jnp.float64)
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    s, c = _kernel_sin(r), _kernel_cos(r)
    # quadrant 0..3, k mod 4 without `jnp.mod` (k is an integer-valued float, so every
    # operation here is exact; XLA:CPU treats a float remainder as expensive and will
    # not fuse it into more than one consumer, which splits the vector field's loop)
    q = k - 4.0 * jnp.floor(k * 0.25)
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


@jax.custom_jvp
def sin(x):
    return _sincos(x)[0]


@jax.custom_jvp
def cos(x):
    return _sincos(x)[1]


@sin.defjvp
def _sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return s, c * dx


@cos.defjvp
def _cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sincos(x)
    return c, -s * dx


def _atan_small(t):
    """atan(t) for |t| <= tan(pi/8) (fdlibm's polynomial, valid to |t| < 7/16)."""
    z = t * t
    w = z * z
    s1 = z * (_AT[0] + w * (_AT[2] + w * (_AT[4] + w * (_AT[6] + w * (_AT[8]
                                                                       + w * _AT[10])))))
    s2 = w * (_AT[1] + w * (_AT[3] + w * (_AT[5] + w * (_AT[7] + w * _AT[9]))))
    return t - t * (s1 + s2)


def _atan2(y, x):
    y = jnp.asarray(y, jnp.float64)
    x = jnp.asarray(x, jnp.float64)
    ay, ax = jnp.abs(y), jnp.abs(x)
    swap = ay > ax
    num = jnp.where(swap, ax, ay)
    den = jnp.where(swap, ay, ax)
    a = num / jnp.where(den == 0.0, 1.0, den)  # in [0, 1]; 0/0 (origin) -> 0
    big = a > _TAN_PI8
    t = jnp.where(big, (a - 1.0) / (a + 1.0), a)
    at = _atan_small(t)
    at = jnp.where(big, _PIO4_HI + (at + _PIO4_LO), at)  # atan(a) in [0, pi/4]
    at = jnp.where(swap, _PIO2_HI - (at - _PIO2_LO), at)  # [0, pi/2]
    at = jnp.where(x < 0, _PI - (at - _PI_LO), at)  # [0, pi]
    return jnp.where(jnp.signbit(y), -at, at)


@jax.custom_jvp
def atan2(y, x):
    return _atan2(y, x)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    r2 = x * x + y * y
    return _atan2(y, x), (x * dy - y * dx) / r2
