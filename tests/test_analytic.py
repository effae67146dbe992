"""Analytic reference cases.

A hopper dropped (or thrown) with its leg at the swing rest length `l0 - l0_des` and
at the desired angle (`phi = phi_d`), everything moving together, feels no spring force
and no swing torque: it is a rigid body in free fall. Touchdown then happens at the
ballistic time `t = (v + sqrt(v^2 + 2 g h)) / g` (foot height h, upward speed v) and
the apex at `t = v / g`; tolerance 1e-10 s (the event-location target).
"""

import math

import numpy as np
import pytest

import ultmodel_jax as u
from ultmodel_jax import dynamics as dyn


def _rigid_start(h, v, xd, p, s):
    phi = 1.25
    l = float(p.l0) - float(s.l0_des)
    y_h = h + l * math.sin(phi)
    x0 = np.array([0.0, y_h + float(p.d), l * math.cos(phi), h, 0.0, xd, v, xd, v, 0.0])
    return x0, phi


@pytest.mark.parametrize("h,v,xd", [(0.05, 0.0, 0.0), (0.12, 0.0, 3.0), (0.03, 1.2, 2.0)])
def test_ballistic_touchdown_and_apex_times(h, v, xd):
    p, s = u.Params(), u.Setpoints(2.0, 0.087)
    x0, phi = _rigid_start(h, v, xd, p, s)
    assert float(dyn.leg_length(x0, p)) == pytest.approx(0.913, abs=1e-12)
    assert float(dyn.leg_angle(x0, p)) == pytest.approx(phi, abs=1e-12)
    sim = u.simulate(x0, p, s, n_steps=1, phi_d0=phi)
    g = float(p.g)
    t_td = (v + math.sqrt(v * v + 2 * g * h)) / g
    assert float(sim.touchdown.t[0]) == pytest.approx(t_td, abs=1e-10)
    x_td = np.asarray(sim.touchdown.state[0])
    assert x_td[6] == pytest.approx(v - g * t_td, abs=1e-8)  # trunk speed unchanged
    assert x_td[5] == pytest.approx(xd, abs=1e-8)
    assert x_td[3] == pytest.approx(0.0, abs=1e-10)
    np.testing.assert_array_equal(x_td[7:9], 0.0)  # plastic impact


def test_free_fall_apex_time():
    p, s = u.Params(), u.Setpoints(2.0, 0.087)
    x0, phi = _rigid_start(0.05, 1.5, 0.0, p, s)
    from ultmodel_jax.hybrid import KIND_APEX, advance, flight_start

    hs, kind = advance(flight_start(x0, 0.0, phi), p, s, u.Thresholds(), u.SolverOptions())
    assert int(kind) == KIND_APEX
    assert float(hs.t) == pytest.approx(1.5 / float(p.g), abs=1e-10)
    assert float(hs.x[1]) == pytest.approx(x0[1] + 1.5**2 / (2 * float(p.g)), abs=1e-9)
