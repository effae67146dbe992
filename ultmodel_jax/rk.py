"""The explicit Runge-Kutta step of the sweep engine, with diffrax's own tableaus
and dense output.

`diffrax`'s explicit RK solvers build their stages with a scan and tensor contractions;
under a wide `vmap` on the CPU those become many tiny batched matrix products (about
1.2 us per lane-step measured here for Tsit5). This step spells each stage's
combination out as plain elementwise arithmetic on the same coefficients (diffrax's
class-level tableau, read by `tableau(solver)`), one `lax.switch` branch per stage,
and runs the stages in a `lax.fori_loop`, so that the vector field is in the program
once. (Until 2026-12-18 the stages were unrolled, the vector field in the program once
per stage and once more per stage of the event polish: the engine's pool program
compiled about 3x longer, and ran slower, docs/benchmarks.md.) Its dense output is
the solver's own `interpolation_cls`.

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
    lanes that need dense output).

    The stages run in a `lax.fori_loop`, the vector field in its body; stage `i`'s
    input is `_comb` of the stages before it in branch `i` of a `lax.switch`, its
    zero coefficients skipped. (Spelt instead as one sum over a zero-padded row, the
    coefficients as array elements, it differed from the unrolled step in the last
    bit in 33 of 200 random steps of a test field; the switch gave none of 200.)"""
    return step_in(tab, f, t0, y0, dt, f0, args)[:4]


def step_in(tab: ERK, f, t0, y0, dt, f0, args, buffer=None):
    """`step`, its stages built in `buffer` (`(stages,) + f0.shape`, e.g. the previous
    step's, carried by a loop; its contents are never read, each stage is written
    before it is used; None: a fresh one of zeros): `(y1, y_error, f1, fs, buffer)`.
    The same values as `step`, without filling a fresh buffer with zeros in every
    step."""
    n = len(tab.a)
    if buffer is None:
        buffer = jnp.zeros((n + 1,) + jnp.shape(f0), jnp.result_type(f0))

    def combination(row):
        return lambda ks: _comb(y0, dt, row, [ks[j] for j in range(len(row))])

    branches = [combination(row) for row in tab.a]
    c = jnp.asarray(tab.c[:n])

    def stage(i, carry):
        ks, _ = carry
        yi = jax.lax.switch(i, branches, ks)
        return ks.at[i + 1].set(f(t0 + c[i] * dt, yi, args)), yi

    ks0 = buffer.at[0].set(f0)
    ks, y1 = jax.lax.fori_loop(0, n, stage, (ks0, jnp.asarray(y0, ks0.dtype)))
    # FSAL: the last stage's input is the solution, y1 = y0 + dt sum(b_i k_i)
    fs = tuple(ks[i] for i in range(n + 1))
    y_err = dt * sum(e * k for e, k in zip(tab.e, fs, strict=True) if e != 0.0)
    return y1, y_err, fs[-1], fs, ks


def increments(fs, dt):
    """The stage increments `k = dt * f_i`, `(stages, ...)`: diffrax's dense-output
    data for the stages `fs` of `step`."""
    return dt * jnp.stack(fs)
