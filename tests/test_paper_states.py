"""The paper's two published apex states (spec section 7) run through `simulate` with
the Table I gains: what this model does with them, recorded and checked.

References: the paper's numbers (Fig. "eigen") and spec section 7's account: neither
state is a fixed point of this model and both fall within three steps; in 'X' the leg
is 1.263 m long at the apex. The SciPy reference agrees on the outcome (test_reference).
"""

import jax.numpy as jnp
import pytest

import ultmodel_jax as u
from ultmodel_jax import dynamics as dyn
from ultmodel_jax import return_maps as rm
from ultmodel_jax.results import Result


@pytest.mark.parametrize("name", ["diamond", "X"])
def test_published_state_falls_within_three_steps(name):
    x0, (xd, l0d) = u.PAPER_STATES[name]
    s = u.Setpoints(xd, l0d)
    sim = u.simulate(x0, u.Params(), s, n_steps=100)
    res = Result(int(sim.result))
    assert res.is_fall
    assert int(sim.steps_completed) < 3
    # the paper claims a stable limit cycle; this model pitches forward in flight
    assert res == Result.TRUNK_TILT
    assert float(sim.x_end[4]) >= 1.2 - 1e-9


def test_published_states_are_not_fixed_points():
    for name in ("diamond", "X"):
        x0, (xd, l0d) = u.PAPER_STATES[name]
        s = u.Setpoints(xd, l0d)
        p = u.Params()
        z = rm.state_to_apex(jnp.asarray(x0), u.controller.angle_of_attack(x0[5], p, s))
        r = rm.apex_map(z, p, s)
        # either the map is undefined (the hop falls) or it moves the state
        assert Result(int(r.result)).is_fall or float(jnp.max(jnp.abs(r.z - z))) > 1e-2


def test_x_state_has_overlong_leg():
    x0, _ = u.PAPER_STATES["X"]
    assert float(dyn.leg_length(x0, u.Params())) == pytest.approx(1.263, abs=5e-4)
    x0, _ = u.PAPER_STATES["diamond"]
    assert float(dyn.leg_length(x0, u.Params())) < 1.0
