"""An unrolled explicit Runge-Kutta step for the sweep engine, with diffrax's own
tableaus and dense output.

`diffrax`'s explicit RK solvers build their stages with a scan and tensor contractions;
under a wide `vmap` on the CPU those become many tiny batched matrix products (about
1.2 us per lane-step measured here for Tsit5). This step spells the stage combinations
out as plain elementwise arithmetic on the same coefficients (diffrax's class-level
tableau, read by `tableau(solver)`), so XLA fuses a lane-step into a few loops. Each
stage's input and vector-field value go through `jax.lax.optimization_barrier`, meant
to keep XLA from fusing a stage into every later stage that reads it; XLA:CPU removes
the barriers from the compiled program (docs/developer.md). Its dense output is the
solver's own `interpolation_cls`.

Supported: diffrax's explicit RK solvers whose tableau is first-same-as-last with the
last stage at the solution: `Tsit5` and `Dopri5` are tested against `simulate`; `Dopri8` was
measured (docs/solvers.md); others of that form (e.g. `Bosh3`) are accepted but untested.
"""

from __future__ import annotations

import functools

import diffrax
import jax
import jax.numpy as jnp


class ERK:
    """The coefficients of one solver as Python floats (compile-time constants)."""

    def __init__(self, solver):
        name = type(solver).__name__
        tab = getattr(type(solver), "tableau", None)
        if not isinstance(solver, diffrax.AbstractERK) or tab is None:
            raise ValueError(
                f"solver option 'solver' must be one of diffrax's explicit Runge-Kutta "
                f"solvers (e.g. diffrax.Tsit5(), diffrax.Dopri5(), diffrax.Dopri8()) for "
                f"the sweep engine, got {name}")
        a = [tuple(float(v) for v in row) for row in tab.a_lower]
        b = tuple(float(v) for v in tab.b_sol)
        c = tuple(float(v) for v in tab.c)
        # exactly: the step returns the last stage's input as the solution
        fsal = bool(tab.fsal) and c[-1] == 1.0 and b[-1] == 0.0 and a[-1] == b[:-1]
        if not fsal:
            raise ValueError(
                f"solver option 'solver': the sweep engine needs a first-same-as-last "
                f"tableau whose last stage is the solution (Tsit5, Dopri5, Dopri8, "
                f"Bosh3), got {name}")
        self.name = name
        self.a, self.c = a, c
        self.e = tuple(float(v) for v in tab.b_error)
        self.stages = len(a) + 1
        self.error_order = int(solver.error_order(diffrax.ODETerm(lambda t, y, p: y)))
        self.interpolation = type(solver).interpolation_cls


@functools.cache
def erk(solver_type) -> ERK:
    return ERK(solver_type())


def tableau(solver) -> ERK:
    """The `ERK` coefficients of a diffrax solver instance (cached by solver type)."""
    if not isinstance(solver, diffrax.AbstractERK):
        return ERK(solver)  # raises the clear error
    return erk(type(solver))


def _comb(y, dt, coeffs, ks):
    acc = None
    for a, k in zip(coeffs, ks, strict=True):
        if a == 0.0:
            continue
        acc = a * k if acc is None else acc + a * k
    return y + dt * acc


def step(tab: ERK, f, t0, y0, dt, f0, args):
    """One step of size `dt` from `(t0, y0)` with `f0 = f(t0, y0)` (FSAL).

    Returns `(y1, y_error, f1, fs)`: `f1 = f(t1, y1)` is the next step's `f0`; `fs`
    is the tuple of the stages' vector-field values `f_i`, from which `increments`
    makes the dense-output data diffrax's `interpolation_cls(t0=, t1=, y0=, y1=, k=)`
    expects (left to the caller, so that a batched caller can first select the few
    lanes that need dense output)."""
    ks = [f0]
    for i, row in enumerate(tab.a):
        # meant to materialise the stage's input once (otherwise every loop XLA splits
        # the vector field into recomputes the combination); it measured faster with
        # Tsit5, but XLA:CPU drops the barriers before fusion, and in the compiled
        # Dopri8 pool some stage combinations are still fused into (and recomputed
        # in) the kernels that read them (profiled 2026-12-15)
        yi = jax.lax.optimization_barrier(_comb(y0, dt, row, ks))
        # a barrier per stage: without it XLA:CPU fuses a stage into each of the later
        # stages that read it and evaluates the vector field again there
        ks.append(jax.lax.optimization_barrier(f(t0 + tab.c[i] * dt, yi, args)))
    # FSAL: the last stage is evaluated at the solution, y1 = y0 + dt sum(b_i k_i)
    y1 = yi
    y_err = dt * sum(e * k for e, k in zip(tab.e, ks, strict=True) if e != 0.0)
    return y1, y_err, ks[-1], tuple(ks)


def increments(fs, dt):
    """The stage increments `k = dt * f_i`, `(stages, ...)`: diffrax's dense-output
    data for the stages `fs` of `step`."""
    return dt * jnp.stack(fs)
