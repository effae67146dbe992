"""The benchmark's workload, shared by the scripts under `sweeps/`: the stable limit
cycle of `ultmodel_jax.starts` (c = 3800 Nm/rad, d_VPP = 0.1 m, the other values
Table I, at (xd_c_des, l0_des) = (2.5, 0.05): 1.02 m/s, largest |multiplier| 0.770),
refined by Newton from its rounded apex point, and the basin map of start offsets
around it (initial height `d_y_c` x forward speed `d_xd_c`)."""

from __future__ import annotations


def stable_cycle():
    """`(params, setpoints, fixed_point, x_star, phi_star)`: the cycle (Newton's
    `FixedPoint`) and its apex as a flight state (numpy, `(10,)`) and the first swing's
    `phi_d` (float). Exits with a message if Newton does not converge."""
    import numpy as np

    from ultmodel_jax.cycles import newton_fixed_point
    from ultmodel_jax.params import Params, Setpoints
    from ultmodel_jax.return_maps import apex_to_state
    from ultmodel_jax.starts import STABLE_GUESS, STABLE_PARAMS, STABLE_SETPOINT

    p, s = Params(**STABLE_PARAMS), Setpoints(*STABLE_SETPOINT)
    fp = newton_fixed_point(np.array(STABLE_GUESS), p, s)
    if not bool(fp.converged):
        raise SystemExit(f"Newton did not converge (residual {float(fp.residual):.2e})")
    x_star, phi_star = apex_to_state(fp.z)
    return p, s, fp, np.asarray(x_star), float(phi_star)


def basin_axes(n: int, half_width: float = 0.04) -> dict:
    """The basin map's axes, `n` values each: `d_y_c` in +-`half_width` (m), `d_xd_c`
    in +-10 `half_width` (m/s) (the full preset: `basin_axes(64)`)."""
    h = half_width
    return {"d_y_c": f"{-h}:{h}:{n}", "d_xd_c": f"{-10 * h}:{10 * h}:{n}"}
