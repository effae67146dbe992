"""JAX simulator vs the independent SciPy reference (tests/reference_model.py).

Reference: solve_ivp DOP853 at rtol = atol = 1e-12 with terminal events (Brent root
finding). JAX: the package defaults (Tsit5, rtol 1e-9, atol 1e-10, the paper's).
Tolerance: every event time and every event state component within 1e-7 (absolute),
and the same sequence of events and the same final result.
"""

import pytest
from helpers import MULTI_STEP_START, assert_events_match
from reference_model import RefParams, simulate_ref

import ultmodel_jax as u

TOL = 1e-7

CASES = [
    # (id, Params kwargs, (xd_c_des, l0_des), start)
    ("c3800-multistep", dict(c=3800.0), (2.5, 0.05), MULTI_STEP_START),
    ("c3800-upright", dict(c=3800.0), (2.5, 0.05), "upright"),
    ("tableI-upright", {}, (5.0, 0.087), "upright"),
    ("tableI-diamond", {}, (5.0, 0.087), "diamond"),
    ("tableI-X", {}, (4.6, 0.091), "X"),
    ("damped-leg-offset-vpp", dict(c=3000.0, b_leg=150.0, delta=0.05, d_vpp=0.15),
     (3.0, 0.06), "upright"),
]


@pytest.mark.parametrize("name,pk,sp,start", CASES, ids=[c[0] for c in CASES])
def test_matches_scipy_reference(name, pk, sp, start):
    p = u.Params(**pk)
    s = u.Setpoints(*sp)
    x0 = u.start_state(start, p, s) if isinstance(start, str) else start
    sim = u.simulate(x0, p, s, n_steps=10)
    ref, ref_result = simulate_ref(x0, RefParams(**pk, xd_c_des=sp[0], l0_des=sp[1]), 10)
    got = assert_events_match(sim, ref, ref_result, TOL)
    assert len(got) >= 2
    n_td = sum(e[0] == "touchdown" for e in ref)
    assert int(sim.steps_completed) == max(n_td - 1, 0)


def test_multistep_case_really_has_several_steps():
    """The comparison above covers full cycles (not just one touchdown)."""
    s = u.Setpoints(2.5, 0.05)
    sim = u.simulate(MULTI_STEP_START, u.Params(c=3800.0), s, n_steps=10)
    assert int(sim.steps_completed) >= 3
