"""Parameters: defaults (Table I), float64, bad input raises ValueError naming the field,
no recompilation when values change."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ultmodel_jax as u
from ultmodel_jax.simulation import _simulate_jit


def test_table_one_defaults_and_float64():
    p, s, t = u.Params(), u.Setpoints(), u.Thresholds()
    assert jax.config.jax_enable_x64
    expect = dict(m_c=80.0, m_f=3.4, J=5.0, d=0.1, l0=1.0, k=21000.0, c=1900.0, b=80.37,
                  phi0=math.radians(70), K=0.15, d_vpp=0.25, delta=0.0, g=9.81, b_leg=0.0)
    for name, v in expect.items():
        leaf = getattr(p, name)
        assert leaf.dtype == jnp.float64
        assert float(leaf) == v, name
    assert (float(s.xd_c_des), float(s.l0_des)) == (5.0, 0.087)
    assert (float(t.y_c_min), float(t.theta_max), float(t.t_phase_max),
            float(t.t_phase_min)) == (0.5, 1.2, 2.0, 0.005)


BAD = [
    ("m_c", 0.0, "> 0"), ("m_f", -3.4, "> 0"), ("J", 0.0, "> 0"), ("k", -1.0, "> 0"),
    ("l0", 0.0, "> 0"), ("d", -0.1, ">= 0"), ("c", -1.0, ">= 0"), ("b", -1.0, ">= 0"),
    ("b_leg", -1.0, ">= 0"), ("phi0", 4.0, "(0, pi)"), ("g", -9.81, ">= 0"),
    ("l0_des", -0.01, "[0, l0)"), ("l0_des", 1.0, "[0, l0)"), ("K", float("nan"), "finite"),
    ("m_c", float("inf"), "finite"), ("xd_c_des", float("nan"), "finite"),
    ("theta_max", 0.0, "(0, pi]"), ("t_phase_max", 0.0, "> 0"),
    ("t_phase_min", 5.0, "< t_phase_max"), ("k", np.array([1.0, 2.0]), "shape"),
]


@pytest.mark.parametrize("name,value,words", BAD, ids=[f"{b[0]}={b[1]}" for b in BAD])
def test_bad_values_raise_naming_the_field(name, value, words):
    p, s, t = u.with_values(u.Params(), u.Setpoints(), **{name: value})
    with pytest.raises(ValueError, match=name) as info:
        u.simulate(u.start_state("upright"), p, s, thresholds=t, n_steps=1)
    assert words in str(info.value)


def test_bad_state_and_options():
    with pytest.raises(ValueError, match="x0 must have shape"):
        u.simulate(np.zeros(9), n_steps=1)
    with pytest.raises(ValueError, match="x0 must be finite"):
        u.simulate(np.full(10, np.nan), n_steps=1)
    with pytest.raises(ValueError, match="n_steps"):
        u.simulate(u.start_state("upright"), n_steps=0)
    with pytest.raises(ValueError, match="unknown parameter 'kk'"):
        u.with_values(u.Params(), u.Setpoints(), kk=1.0)
    with pytest.raises(ValueError, match="rtol"):
        u.SolverOptions(rtol=-1.0)
    with pytest.raises(ValueError, match="unknown start"):
        u.start_state("nope")


def test_new_values_do_not_recompile():
    x0 = u.start_state("upright")
    u.simulate(x0, n_steps=2)
    n = _simulate_jit._cache_size()
    for c, xd, y_min in [(2500.0, 4.0, 0.45), (3800.0, 2.5, 0.5)]:
        p, s, t = u.with_values(u.Params(), u.Setpoints(), c=c, xd_c_des=xd, y_c_min=y_min)
        u.simulate(x0 + 0.01, p, s, thresholds=t, n_steps=2)
    # nor another number of steps up to 128 (the step count is an array leaf; the
    # records are cut to the run's length)
    for n_steps in (1, 7, 100, 128):
        sim = u.simulate(x0, n_steps=n_steps)
        assert sim.touchdown.t.shape == (n_steps + 1,)
        assert sim.apex.t.shape == sim.step_result.shape == (n_steps,)
    assert _simulate_jit._cache_size() == n


def test_parameters_are_differentiable():
    """d(first touchdown time)/d(g) exists and matches a central difference."""
    x0 = jnp.asarray(u.start_state("upright"))

    def t_td(g):  # (the differences run the program that other tests' runs share)
        return u.simulate(x0, u.Params(g=g), n_steps=1, phi_d0=1.2217).touchdown.t[0]

    d = jax.jacfwd(t_td)(9.81)
    fd = (t_td(9.81 + 1e-4) - t_td(9.81 - 1e-4)) / 2e-4
    assert float(d) == pytest.approx(float(fd), rel=1e-6)
    assert float(d) < 0
