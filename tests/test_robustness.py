"""Property-based: random (valid) parameters, set-points and flight states never crash
`simulate` and never return an unexplained NaN.

"Explained" means: every event marked valid has finite time, state and phi_d; a run
whose result is COMPLETED has all N + 1 touchdowns; every result code is a known one;
invalid entries are exactly the NaN-filled ones.
"""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ultmodel_jax as u
from ultmodel_jax.results import Result

N = 3


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m_c=st.floats(20, 150), m_f=st.floats(0.5, 10), J=st.floats(1, 20),
    k=st.floats(5e3, 6e4), c=st.floats(0, 8000), b=st.floats(0, 300),
    K=st.floats(-0.3, 0.3), d_vpp=st.floats(-0.3, 0.6), b_leg=st.floats(0, 300),
    xd=st.floats(0, 8), l0_des=st.floats(0, 0.3),
    state=st.lists(st.floats(-1, 1), min_size=10, max_size=10),
)
def test_simulate_never_crashes_or_leaks_nan(m_c, m_f, J, k, c, b, K, d_vpp, b_leg, xd,
                                              l0_des, state):
    p = u.Params(m_c=m_c, m_f=m_f, J=J, k=k, c=c, b=b, K=K, d_vpp=d_vpp, b_leg=b_leg)
    s = u.Setpoints(xd, l0_des)
    base = u.start_state("upright", p, s)
    scale = np.array([0.2, 0.2, 0.3, 0.05, 0.5, 2.0, 1.0, 3.0, 2.0, 3.0])
    x0 = base + scale * np.asarray(state)
    sim = u.simulate(x0, p, s, n_steps=N)
    code = Result(int(sim.result))  # raises if the code is unknown
    for ev in (sim.touchdown, sim.liftoff, sim.apex):
        valid = np.asarray(ev.valid)
        assert np.all(np.isfinite(np.asarray(ev.t)[valid]))
        assert np.all(np.isfinite(np.asarray(ev.state)[valid]))
        assert np.all(np.isfinite(np.asarray(ev.phi_d)[valid]))
        assert np.all(np.isnan(np.asarray(ev.t)[~valid]))
    steps = int(sim.steps_completed)
    assert 0 <= steps <= N
    assert np.all(np.isfinite(np.asarray(sim.x_end))) or code in (
        Result.SOLVER_FAILED, Result.SOLVER_MAX_STEPS)
    if code == Result.COMPLETED:
        assert steps == N and np.all(np.asarray(sim.touchdown.valid))
    else:
        assert steps < N
    sr = [Result(int(c)) for c in np.asarray(sim.step_result)]
    assert sr[:steps] == [Result.COMPLETED] * steps
