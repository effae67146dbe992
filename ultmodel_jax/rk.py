"""An unrolled Tsit5 step for the sweep engine, with diffrax's own tableau and dense
output.

`diffrax.Tsit5.step` builds its stages with a scan and tensor contractions; under a
wide `vmap` on the CPU those become many tiny batched matrix products (about 1.2 us per
lane-step measured here). This step spells the six stage combinations out as plain
elementwise arithmetic on the same coefficients (`diffrax.Tsit5.tableau`), so XLA fuses
a lane-step into a few loops; an optimisation barrier after each vector-field
evaluation keeps XLA from fusing a stage into every later stage that reads it (which
evaluates the vector field again there). Its dense output is
`diffrax.Tsit5.interpolation_cls`.
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

_TAB = diffrax.Tsit5.tableau
_A = [tuple(float(v) for v in row) for row in _TAB.a_lower]
_C = tuple(float(v) for v in _TAB.c)
_B = tuple(float(v) for v in _TAB.b_sol)
_E = tuple(float(v) for v in _TAB.b_error)
ERROR_ORDER = 5
Interpolation = diffrax.Tsit5.interpolation_cls


def _comb(y, dt, coeffs, ks):
    acc = None
    for a, k in zip(coeffs, ks, strict=True):
        if a == 0.0:
            continue
        acc = a * k if acc is None else acc + a * k
    return y + dt * acc


def step(f, t0, y0, dt, f0, args):
    """One Tsit5 step of size `dt` from `(t0, y0)` with `f0 = f(t0, y0)` (FSAL).

    Returns `(y1, y_error, f1, k)`: `f1 = f(t1, y1)` is the next step's `f0`; `k`
    (7, n) are the stage increments `dt * f_i`, the dense-output data diffrax's
    `Tsit5.interpolation_cls(t0=, t1=, y0=, y1=, k=)` expects."""
    ks = [f0]
    for i, row in enumerate(_A):
        yi = _comb(y0, dt, row, ks)
        # a barrier per stage: without it XLA:CPU fuses a stage into each of the later
        # stages that read it and evaluates the vector field again there
        ks.append(jax.lax.optimization_barrier(f(t0 + _C[i] * dt, yi, args)))
    # FSAL: the last stage is evaluated at the solution, y1 = y0 + dt sum(b_i k_i)
    y1 = yi
    y_err = dt * sum(e * k for e, k in zip(_E, ks, strict=True) if e != 0.0)
    return y1, y_err, ks[-1], dt * jnp.stack(ks)


# the FSAL structure this step relies on
assert len(_A) == 6 and np.isclose(_C[-1], 1.0) and np.allclose(_A[-1], _B[:-1])
assert _B[-1] == 0.0
