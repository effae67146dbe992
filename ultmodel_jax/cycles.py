"""Limit cycles: fixed points of a return map by Newton's method with the exact
(forward-mode autodiff) Jacobian through the event-handled solves.

A first, minimal version (`newton_fixed_point`); the full stability analysis (multi-
start search, multipliers, sensitivities, continuation) builds on it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from .params import Params, Setpoints, Thresholds
from .results import Result
from .return_maps import return_map
from .solver import SolverOptions


class FixedPoint(eqx.Module):
    z: jnp.ndarray
    residual: jnp.ndarray  # max |P(z) - z|
    iterations: jnp.ndarray
    jacobian: jnp.ndarray  # DP(z)
    multipliers: jnp.ndarray  # eigenvalues of DP(z), complex
    map_result: jnp.ndarray  # Result of the map at z
    converged: jnp.ndarray  # bool


@eqx.filter_jit
def newton_fixed_point(z0, params: Params | None = None, setpoints: Setpoints | None = None,
                       thresholds: Thresholds | None = None, *, section: str = "apex",
                       opts: SolverOptions | None = None, tol: float = 1e-11,
                       max_steps: int = 30) -> FixedPoint:
    """Solve `P(z) = z` by `optimistix.Newton` (Jacobian by `jax.jacfwd`, LU solve)."""
    params = Params() if params is None else params
    setpoints = Setpoints() if setpoints is None else setpoints
    thresholds = Thresholds() if thresholds is None else thresholds
    opts = SolverOptions() if opts is None else opts
    P = return_map(section)

    def F(z, _):
        r = P(z, params, setpoints, thresholds, opts)
        return jnp.where(r.result == Result.COMPLETED, r.z - z, jnp.nan)

    sol = optx.root_find(F, optx.Newton(rtol=tol, atol=tol, linear_solver=lx.LU()),
                         jnp.asarray(z0, jnp.float64), throw=False, max_steps=max_steps)
    z = sol.value
    r = P(z, params, setpoints, thresholds, opts)
    J = jax.jacfwd(lambda zz: P(zz, params, setpoints, thresholds, opts).z)(z)
    res = jnp.max(jnp.abs(r.z - z))
    return FixedPoint(z=z, residual=res, iterations=sol.stats["num_steps"], jacobian=J,
                      multipliers=jnp.linalg.eigvals(J), map_result=r.result,
                      converged=(res <= 1e-10) & (r.result == Result.COMPLETED))
