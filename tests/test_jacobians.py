"""Exact Jacobians of the return maps (forward-mode autodiff through the event-handled
solves, event times through the root finder by the implicit function theorem) against
central differences of the same maps.

Reference: central differences `D(h) = (P(z + h e_j) - P(z - h e_j)) / 2h` with one
Richardson step, `(4 D(h/2) - D(h)) / 3` (error O(h^4); some map points are strongly
curved: at the third lift-off plain `D(1e-5)` is off by 1e-2 relative and converges to
the autodiff value as h^2), h = 1e-5, both at tight solver tolerances (rtol = atol =
1e-12, events to 1e-13 s). Tolerance: relative
error <= 1e-5 in every entry larger than 1e-3 * max|DP|, absolute <= 1e-5 * max|DP|
elsewhere. States: several points of a multi-step simulation on each section; every
map crosses the touchdown impact (the touchdown map starts just after it).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import MULTI_STEP_START

import ultmodel_jax as u
from ultmodel_jax import return_maps as rm
from ultmodel_jax.results import Result

P, S = u.Params(c=3800.0), u.Setpoints(2.5, 0.05)
TIGHT = u.SolverOptions(rtol=1e-12, atol=1e-12, event_tol=1e-13, max_solver_steps=16384)
H = 1e-5


@pytest.fixture(scope="module")
def sim():
    s = u.simulate(MULTI_STEP_START, P, S, n_steps=10)
    assert int(s.steps_completed) >= 3
    return s


def _points(sim, section, ks=(0, 1, 2)):
    out = []
    for k in ks:
        if section == "apex":
            out.append(rm.state_to_apex(jnp.asarray(sim.apex.state[k]), sim.apex.phi_d[k]))
        elif section == "touchdown":
            out.append(rm.state_to_touchdown(jnp.asarray(sim.touchdown.state[k + 1])))
        else:
            out.append(rm.state_to_liftoff(jnp.asarray(sim.liftoff.state[k]),
                                           sim.liftoff.phi_d[k]))
    return out


_FNS = {}


def _fns(section):
    if section not in _FNS:
        m = rm.return_map(section)
        f = jax.jit(lambda z: m(z, P, S, opts=TIGHT))
        jac = jax.jit(jax.jacfwd(lambda z: m(z, P, S, opts=TIGHT).z))
        _FNS[section] = (f, jac)
    return _FNS[section]


def _central(f, z, h):
    n = z.shape[0]
    d = np.zeros((n, n))
    for j in range(n):
        e = np.zeros(n)
        e[j] = h
        rp, rm_ = f(z + e), f(z - e)
        assert int(rp.result) == int(rm_.result) == Result.COMPLETED
        d[:, j] = (np.asarray(rp.z) - np.asarray(rm_.z)) / (2 * h)
    return d


@pytest.mark.parametrize("section", ["apex", "touchdown", "liftoff"])
def test_jacobian_matches_central_differences(sim, section):
    f, jac = _fns(section)
    # the third lift-off lies close to the fall that ends this run: see the next test
    for z in _points(sim, section, (0, 1) if section == "liftoff" else (0, 1, 2)):
        assert int(f(z).result) == Result.COMPLETED
        J = np.asarray(jac(z))
        fd = (4 * _central(f, z, H / 2) - _central(f, z, H)) / 3
        scale = np.max(np.abs(fd))
        big = np.abs(fd) > 1e-3 * scale
        rel = np.abs(J - fd)[big] / np.abs(fd)[big]
        assert rel.max() <= 1e-5, (section, rel.max())
        assert np.max(np.abs(J - fd)[~big], initial=0.0) <= 1e-5 * scale


def test_apex_jacobian_has_three_structural_zeros(sim):
    """The impact forgets the foot's velocity and height: the apex map factors through
    the 6-dimensional touchdown section, so DP has rank <= 6 (three zero singular
    values and multipliers)."""
    _, jac = _fns("apex")
    J = np.asarray(jac(_points(sim, "apex")[1]))
    sv = np.linalg.svd(J, compute_uv=False)
    assert np.all(sv[-3:] <= 1e-9 * sv[0]) and sv[-4] > 1e-6 * sv[0]
    lam = np.sort(np.abs(np.linalg.eigvals(J)))
    assert np.all(lam[:3] <= 1e-6 * lam[-1])


def test_central_differences_converge_to_autodiff_at_a_curved_point(sim):
    """At the third lift-off (the run falls one step later) the map is strongly curved
    (entries of DP up to ~400): central differences approach the autodiff Jacobian as
    h^2, so the autodiff value is the limit, not an artefact."""
    f, jac = _fns("liftoff")
    z = _points(sim, "liftoff", (2,))[0]
    J = np.asarray(jac(z))
    errs = []
    for h in (1e-4, 1e-5):
        d = np.stack([(np.asarray(f(z + h * e).z) - np.asarray(f(z - h * e).z)) / (2 * h)
                      for e in np.eye(6)], 1)
        errs.append(np.max(np.abs(d - J)))
    assert np.max(np.abs(J)) > 100
    assert errs[1] < errs[0] / 30  # ~h^2: 100x per decade (measured 1.6 -> 9.6e-3 rel)
    assert errs[1] <= 1e-2 * np.max(np.abs(J))
