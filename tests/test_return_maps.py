"""Return maps on the apex, touchdown and lift-off sections agree with `simulate`
(the next section crossing of a simulation, to 1e-9) and their coordinates round-trip
exactly."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MULTI_STEP_START

import ultmodel_jax as u
from ultmodel_jax import return_maps as rm
from ultmodel_jax.results import Result

P, S = u.Params(c=3800.0), u.Setpoints(2.5, 0.05)


@pytest.fixture(scope="module")
def sim():
    s = u.simulate(MULTI_STEP_START, P, S, n_steps=10)
    assert int(s.steps_completed) >= 3
    return s


def _section_points(sim, section, i):
    if section == "apex":
        ev = sim.apex
        f = lambda k: rm.state_to_apex(jnp.asarray(ev.state[k]), ev.phi_d[k])  # noqa: E731
    elif section == "touchdown":
        ev = sim.touchdown
        f = lambda k: rm.state_to_touchdown(jnp.asarray(ev.state[k]))  # noqa: E731
    else:
        ev = sim.liftoff
        f = lambda k: rm.state_to_liftoff(jnp.asarray(ev.state[k]), ev.phi_d[k])  # noqa: E731
    return f(i), f(i + 1), float(ev.t[i + 1] - ev.t[i])


@pytest.mark.parametrize("section", ["apex", "touchdown", "liftoff"])
def test_map_equals_simulation(sim, section):
    z, z_next, period = _section_points(sim, section, 1)
    assert len(rm.SECTIONS[section]) == z.shape[0]
    r = rm.return_map(section)(z, P, S)
    assert int(r.result) == Result.COMPLETED
    np.testing.assert_allclose(np.asarray(r.z), np.asarray(z_next), rtol=0, atol=1e-9)
    assert float(r.period) == pytest.approx(period, abs=1e-9)
    # the segment log (posture integrals) tiles the return: each segment starts where
    # the one before ended, from 0 to the period, and the first starts at z
    log = r.segments
    t0, t1 = np.asarray(log.t0), np.asarray(log.t1)
    np.testing.assert_array_equal(t0[1:], t1[:-1])
    assert t0[0] == 0.0 and t1[-1] == float(r.period) and np.all(t1 >= t0)
    x0, _ = rm.from_section(section, z, P, S)
    np.testing.assert_array_equal(np.asarray(log.x0[0]), np.asarray(x0))


def test_recorded_states_are_strongly_typed(sim):
    """A jitted function of a recorded state is traced once for it and for a NumPy copy
    of it: the records are float64, not weakly typed (filled from the Python NaN
    alone they were, and each such function compiled twice, e.g. a return map's
    Jacobian checked at recorded points and at points moved by NumPy offsets)."""
    for rec in (sim.touchdown, sim.liftoff, sim.apex):
        assert not any(a.weak_type for a in (rec.t, rec.state, rec.phi_d))
    traces = []
    f = jax.jit(lambda x: traces.append(x) or 2.0 * x)
    x = sim.apex.state[1]
    for arg in (x, np.asarray(x), x + np.zeros(10), rm.state_to_apex(x, sim.apex.phi_d[1])):
        f(arg)
    assert len(traces) == 2  # (the state, and the apex point of another shape)


def test_coordinates_round_trip():
    z = jnp.asarray([1.05, 0.3, 0.05, 0.1, 3.0, 3.2, 0.4, -0.5, 1.2])
    x, pd = rm.apex_to_state(z)
    np.testing.assert_array_equal(np.asarray(rm.state_to_apex(x, pd)), np.asarray(z))
    zt = jnp.asarray([-0.3, 0.95, 0.05, 3.0, -0.4, 0.2])
    x, _ = rm.touchdown_to_state(zt, P, S)
    np.testing.assert_array_equal(np.asarray(rm.state_to_touchdown(x)), np.asarray(zt))
    zl = jnp.asarray([0.98, -0.05, 3.0, 0.6, -0.2, 1.3])
    x, pd = rm.liftoff_to_state(zl, P)
    np.testing.assert_array_equal(np.asarray(rm.state_to_liftoff(x, pd)), np.asarray(zl))
    assert float(u.dynamics.leg_length(x, P)) == pytest.approx(1.0, abs=1e-14)
    assert float(u.dynamics.leg_angle(x, P)) > np.pi / 2  # foot behind the hip


def test_failures_are_codes():
    # no lift-off geometry: hip more than l0 above the foot
    r = rm.liftoff_map(jnp.asarray([1.5, 0.0, 3.0, 0.5, 0.0, 1.2]), P, S)
    assert int(r.result) == Result.INVALID_START
    # the paper's 'diamond' apex falls on the way (Table I gains)
    x = u.start_state("diamond")
    z = rm.state_to_apex(jnp.asarray(x), 1.2217 + 0.15 * (5.0 - x[5]))
    r = rm.apex_map(z)
    assert Result(int(r.result)).is_fall
    with pytest.raises(ValueError, match="unknown section"):
        rm.return_map("nope")
