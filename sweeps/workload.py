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


def reference_params():
    """The cycle's parameters for the tests' independent SciPy model
    (`tests/reference_model.py`'s `RefParams`), which the scripts' baselines run."""
    import os
    import sys

    tests = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)
    from reference_model import RefParams

    from ultmodel_jax.starts import STABLE_PARAMS, STABLE_SETPOINT

    return RefParams(**STABLE_PARAMS, xd_c_des=STABLE_SETPOINT[0],
                     l0_des=STABLE_SETPOINT[1])


def grid_starts(x_star, d_y_c, d_xd_c):
    """The basin map's start states, `(len(d_y_c) * len(d_xd_c), 10)`, row-major like
    the sweep's grid: the cycle's apex state with each offset of height and speed."""
    import numpy as np

    x0 = np.repeat(np.asarray(x_star, float)[None], len(d_y_c) * len(d_xd_c), 0)
    x0[:, 1] += np.repeat(np.asarray(d_y_c, float), len(d_xd_c))
    x0[:, 5] += np.tile(np.asarray(d_xd_c, float), len(d_y_c))
    return x0
