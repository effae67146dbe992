"""Physical invariants of the equations of motion (spec section 3 "checks that must
hold") and of the transitions (spec section 5).

- flight with g = 0 and active swing control (and the optional leg damper): total
  linear and angular momentum constant, relative drift <= 1e-8 over 0.3 s;
- stance with tau = 0, xi = 0: trunk kinetic + spring + gravity energy constant,
  relative drift <= 1e-8 over the stance;
- touchdown impact: energy lost = the foot's kinetic energy (to 1e-9 J), trunk velocity
  unchanged;
- stance controller: the total force on the trunk, F - F_tau, is parallel to r_VPP
  (|sin| of the angle between them <= 1e-12) and points from the foot to the VPP.
"""

import dataclasses

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ultmodel_jax as u
from ultmodel_jax import controller as ctl
from ultmodel_jax import dynamics as dyn
from ultmodel_jax import events as ev
from ultmodel_jax.solver import solve_segment


def _integrate(f, x0, t1, n=31):
    ts = jnp.linspace(0.0, t1, n)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f), diffrax.Tsit5(), 0.0, t1, None, jnp.asarray(x0),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-12),
        max_steps=100000)
    return np.asarray(sol.ys)


@pytest.mark.parametrize("b_leg", [0.0, 200.0])
def test_flight_momentum_conserved_without_gravity(b_leg):
    p = u.Params(g=0.0, b_leg=b_leg)
    s = u.Setpoints(5.0, 0.087)
    # a flight state far from the controller's set-point: large torques, leg ringing
    x0 = np.array([0.3, 1.05, 0.1, 0.2, 0.2, 3.0, 0.5, 5.0, 2.0, -1.0])
    phi_d = 1.3

    def f(t, x, args):
        return ctl.vector_field(t, x, ctl.SegmentArgs(p, s, phi_d, jnp.asarray(False),
                                                      jnp.asarray(False)))

    ys = _integrate(f, x0, 0.3)
    taus = [float(ctl.swing_torque(y, p, phi_d)) for y in ys]
    assert max(abs(t) for t in taus) > 100.0  # the controller is really active
    P = np.array([np.asarray(dyn.linear_momentum(y, p)) for y in ys])
    L = np.array([float(dyn.angular_momentum(y, p)) for y in ys])
    assert np.max(np.abs(P - P[0])) <= 1e-8 * np.max(np.abs(P[0]))
    assert np.max(np.abs(L - L[0])) <= 1e-8 * max(abs(L[0]), 1.0)


def test_stance_energy_conserved_without_control():
    p = u.Params()
    # just after touchdown: foot at rest at the origin, leg at 0.95 m, moving forward
    x0 = np.array([-0.3, 0.95, 0.0, 0.0, 0.05, 3.0, -0.5, 0.0, 0.0, 0.3])

    def f(t, x, args):
        return dyn.equations_of_motion(x, p, 0.0, 0.0, jnp.asarray(True))

    ys = _integrate(f, x0, 0.15)
    ls = [float(dyn.leg_length(y, p)) for y in ys]
    assert min(ls) < 0.93  # the spring really works
    E = np.array([float(dyn.energy(y, p)) for y in ys])
    assert np.max(np.abs(E - E[0])) <= 1e-8 * abs(E[0])
    np.testing.assert_array_equal(ys[:, 2:4], np.broadcast_to(x0[2:4], ys[:, 2:4].shape))


def test_impact_energy_loss_is_foot_kinetic_energy():
    p, s, th, opts = u.Params(), u.Setpoints(5.0, 0.087), u.Thresholds(), u.SolverOptions()
    x0 = u.start_state("diamond")
    seg = solve_segment(jnp.asarray(x0), 0.0, 2.0, 1.2, False, False, p, s, th, opts)
    assert int(seg.event) == ev.EV_TOUCHDOWN
    pre = seg.x
    post = ev.touchdown_reset(pre)
    xi = -s.l0_des
    lost = float(dyn.energy(pre, p, xi) - dyn.energy(post, p, xi))
    foot_ke = 0.5 * float(p.m_f) * float(pre[7] ** 2 + pre[8] ** 2)
    assert foot_ke > 1.0
    assert abs(lost - foot_ke) <= 1e-9
    np.testing.assert_array_equal(np.asarray(post[:7]), np.asarray(pre[:7]))
    np.testing.assert_array_equal(np.asarray(post[9]), np.asarray(pre[9]))
    np.testing.assert_array_equal(np.asarray(post[7:9]), 0.0)


@pytest.mark.parametrize("d_vpp,delta", [(0.25, 0.0), (-0.1, 0.0), (0.4, 0.2)])
def test_stance_force_points_along_vpp(d_vpp, delta):
    p = dataclasses.replace(u.Params(), d_vpp=d_vpp, delta=delta)
    rng = np.random.default_rng(3)
    for _ in range(50):
        th = rng.uniform(-0.5, 0.5)
        x = np.array([rng.uniform(-0.4, 0.4), rng.uniform(0.8, 1.0), 0.0, 0.0, th,
                      rng.uniform(0, 5), rng.uniform(-1, 1), 0.0, 0.0, rng.uniform(-2, 2)])
        tau = ctl.stance_torque(x, p)
        F = np.asarray(dyn.trunk_force(x, p, tau, 0.0, jnp.asarray(True)))
        rv = np.asarray(dyn.vpp_vector(x, p))
        sin = (F[0] * rv[1] - F[1] * rv[0]) / (np.linalg.norm(F) * np.linalg.norm(rv))
        assert abs(sin) <= 1e-12
        if float(dyn.leg_length(x, p)) < float(p.l0):
            assert F @ rv > 0  # compressed leg pushes the trunk away from the foot


def test_stance_torque_is_paper_formula_when_compressed():
    """tau = |F| l (r_VPP x r_l)/(r_VPP . r_l) (paper's vector form, factor l added)."""
    p = u.Params()
    x = np.array([-0.2, 0.93, 0.0, 0.0, 0.1, 3.0, 0.0, 0.0, 0.0, 0.0])
    r = np.asarray(dyn.leg_vector(x, p))
    rv = np.asarray(dyn.vpp_vector(x, p))
    l = np.linalg.norm(r)
    Fmag = float(p.k) * (1.0 / l - 1.0) * l
    paper = Fmag * l * (rv[0] * r[1] - rv[1] * r[0]) / (rv @ r)
    assert float(ctl.stance_torque(x, p)) == pytest.approx(paper, rel=1e-13)


def test_hip_torque_sign_extends_the_hip():
    """Positive tau turns the leg towards larger phi (foot backwards), spec section 3."""
    p = u.Params(g=0.0)
    x = np.array([0.0, 1.0, 0.3, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    xdot = dyn.equations_of_motion(jnp.asarray(x), p, 100.0, -0.087, jnp.asarray(False))
    phidd = jax.jvp(lambda xx: dyn.leg_angle_rate(xx, p), (jnp.asarray(x),), (xdot,))[1]
    # at rest phid = 0, so d(phid)/dt along the flow is phi's acceleration
    assert float(phidd) > 0.0
    # The leg turns clockwise (foot backwards), the trunk the other way: counter-
    # clockwise, i.e. theta (positive = forward lean, clockwise) decreases.
    assert float(xdot[9]) < 0


def test_dense_trajectory_is_continuous_and_one_program_for_runs_of_other_lengths():
    """The dense re-integration (`--dense-dt`, animations) ends every phase at the
    state the run has at its next event (the reset zeroes only the foot's velocity),
    and runs with other numbers of phases (re-integrated in batches of
    `DENSE_PHASE_BATCH`, the last padded) share one compiled program."""
    from ultmodel_jax.presets import get
    from ultmodel_jax.return_maps import apex_to_state
    from ultmodel_jax.simulation import (
        DENSE_PHASE_BATCH,
        _dense_phases,
        dense_trajectory,
        phases,
    )

    pr = get("upright_5.0_0.087")
    p, s = u.Params.preset("upright_5.0_0.087"), u.Setpoints(*pr.setpoint)
    x0, phi = apex_to_state(np.asarray(pr.z))
    keep = [0, 1, 2, 3, 4, 5, 6, 9]
    sizes, programs = [], []
    for n in (2, 5):  # 5 phases (one batch of 8) and 11 (two)
        sim = u.simulate(x0, p, s, n_steps=n, phi_d0=phi)
        ph = phases(sim)
        sizes.append(len(ph))
        tr = dense_trajectory(sim, p, s, dt=2e-3)
        for (_, t1, _, _, st), nxt in zip(ph[:-1], ph[1:], strict=True):
            at = np.flatnonzero((tr.stance == st)
                                & np.isclose(tr.t, t1, rtol=0, atol=1e-12))[-1]
            np.testing.assert_allclose(tr.state[at, keep], np.asarray(nxt[2])[keep],
                                       atol=1e-7)
        assert np.all(np.diff(tr.t) >= 0)
        programs.append(_dense_phases._cache_size())  # (this process's programs)
    assert sizes[0] < DENSE_PHASE_BATCH < sizes[1]
    assert programs[1] == programs[0]  # the second run compiled nothing
