"""Limit cycles by Newton with the exact Jacobian, multipliers, and parameter
sensitivities by the implicit function theorem.

References and tolerances:
- Newton converges to |P(z) - z| <= 1e-10 (the issue's criterion) from a 4-digit guess
  of a cycle at c = 3800 Nm/rad, (2.5, 0.05), and to the same cycle (1e-8) from a
  perturbed start state after warm-up steps;
- three multipliers are structurally zero on the apex section (<= 1e-8 relative);
- the Jacobian at the fixed point equals central differences (test_jacobians covers
  the maps; here the spectral radius is checked against a central difference of
  itself);
- dz*/dc and d(max|lambda|)/dc by the IFT vs central differences of Newton fixed points
  at c +- 0.5 Nm/rad: relative error <= 1e-4 (entries > 1e-3 of the largest).
"""

import jax
import numpy as np
import pytest

import ultmodel_jax as u
from ultmodel_jax import starts
from ultmodel_jax.cycles import (
    CycleResult,
    cycle_sensitivity,
    find_cycles,
    find_limit_cycle,
)
from ultmodel_jax.return_maps import apex_to_state

P, S = u.Params(c=3800.0), u.Setpoints(2.5, 0.05)
GUESS = [1.1359, 0.1122, 0.0475, 0.1132, 0.7324, 1.1006, 1.567, 0.3306, 1.4878]


@pytest.fixture(scope="module")
def cycle():
    return find_limit_cycle(P, S, z0=GUESS)


def test_newton_converges_from_guess(cycle):
    assert cycle.result == CycleResult.CONVERGED
    assert cycle.residual <= 1e-10
    assert 1 <= cycle.iterations <= 10
    lam = np.abs(cycle.multipliers)
    assert cycle.structural_zeros == 3
    assert np.all(lam[-3:] <= 1e-8 * lam[0])
    # this cycle is a slow gait (0.73 m/s for a desired 2.5 m/s) and unstable
    assert cycle.z[4] == pytest.approx(0.7324, abs=1e-3)
    assert cycle.spectral_radius > 1.0 and not cycle.stable
    js = cycle.as_json()
    assert js["result"] == "converged" and len(js["multipliers"]) == 9
    # a converged cycle carries its posture (tests/test_posture.py: its accuracy)
    assert js["posture"] == cycle.posture.as_json()
    assert cycle.posture.min_theta < cycle.posture.mean_theta < cycle.posture.max_theta
    assert float(cycle.posture.period) == pytest.approx(cycle.period, abs=1e-12)


def test_newton_from_simulated_state(cycle):
    x, phi = apex_to_state(cycle.z)
    x = np.asarray(x).copy()
    x[1] += 1e-5
    c2 = find_limit_cycle(P, S, x0=x, phi_d0=float(phi), warmup_steps=2)
    assert c2.result == CycleResult.CONVERGED
    np.testing.assert_allclose(c2.z, cycle.z, atol=1e-8)


def test_bad_inputs():
    with pytest.raises(ValueError, match="z0 must be 9 finite numbers"):
        find_limit_cycle(P, S, z0=[1.0, 2.0])
    with pytest.raises(ValueError, match="unknown section"):
        find_limit_cycle(P, S, section="nope", z0=GUESS)


@pytest.mark.slow
def test_ift_sensitivities_match_finite_differences(cycle):
    sens = cycle_sensitivity(cycle, "c", P, S)
    h = 0.5
    plus = find_limit_cycle(u.Params(c=3800.0 + h), S, z0=cycle.z)
    minus = find_limit_cycle(u.Params(c=3800.0 - h), S, z0=cycle.z)
    assert plus.result == minus.result == CycleResult.CONVERGED
    fd = (plus.z - minus.z) / (2 * h)
    big = np.abs(fd) > 1e-3 * np.max(np.abs(fd))
    rel = np.abs(sens["dz"] - fd)[big] / np.abs(fd)[big]
    assert rel.max() <= 1e-4, rel.max()
    fd_rho = (plus.spectral_radius - minus.spectral_radius) / (2 * h)
    assert sens["dspectral_radius"] == pytest.approx(fd_rho, rel=1e-4)
    np.testing.assert_allclose(np.abs(sens["multipliers"]), np.abs(cycle.multipliers),
                               rtol=1e-9, atol=1e-12)
    # its program depends on the section and the solver options, not on the values nor
    # on the name (a one-hot direction argument): another cycle at another c, and a
    # set-point, run the same program
    from ultmodel_jax import cycles

    n = cycles.TRACES["sensitivity"]
    other = cycle_sensitivity(plus, "c", u.Params(c=3800.0 + h), S)
    assert n + cycles.LOADS["sensitivity"] >= 1 and cycles.TRACES["sensitivity"] == n
    assert np.all(np.isfinite(other["dz"]))
    sl = cycle_sensitivity(cycle, "l0_des", P, S)
    assert cycles.TRACES["sensitivity"] == n
    hl = 1e-5
    pl = find_limit_cycle(P, u.Setpoints(S.xd_c_des, S.l0_des + hl), z0=cycle.z)
    ml = find_limit_cycle(P, u.Setpoints(S.xd_c_des, S.l0_des - hl), z0=cycle.z)
    fdl = (pl.z - ml.z) / (2 * hl)
    big = np.abs(fdl) > 1e-3 * np.max(np.abs(fdl))
    assert (np.abs(sl["dz"] - fdl)[big] / np.abs(fdl)[big]).max() <= 1e-4  # (2.2e-7)


STABLE_P = u.Params(c=3800.0, d_vpp=0.1)
STABLE_GUESS = list(starts.STABLE_GUESS)


@pytest.mark.slow
def test_continuation_follows_a_stable_cycle():
    """A stable cycle (max |lambda| 0.77 at c = 3800, d_VPP = 0.1) followed over xd_c_des
    2.5 -> 2.52 with the IFT predictor: every point converges (<= 1e-10) in few Newton
    steps. The cycle is very sensitive to xd_c_des here (d xd_c*/d xd_c_des = 7.5, the
    IFT tangent, matching a finite difference of Newton fixed points to 1 %); its
    spectral radius goes 0.770 -> 0.720 (2.51) -> 0.867 (2.52), and the continuation
    cannot reach 2.55 (Newton fails even with 16 sub-steps: the family ends near there,
    consistent with the narrow surviving band of the steps-to-fall map)."""
    from ultmodel_jax import cycles
    from ultmodel_jax.cycles import continue_cycle

    c0 = find_limit_cycle(STABLE_P, S, z0=STABLE_GUESS)
    assert c0.stable and c0.spectral_radius == pytest.approx(0.770, abs=1e-3)
    programs = cycles.TRACES["tangent"] + cycles.LOADS["tangent"]
    line = continue_cycle(c0, "xd_c_des", [2.51, 2.52], STABLE_P, S)
    assert len(line) == 2
    for c in line:
        assert c.result == CycleResult.CONVERGED and c.residual <= 1e-10
        assert c.iterations <= 6
    assert line[0].spectral_radius == pytest.approx(0.7204, abs=2e-3)
    assert line[1].spectral_radius == pytest.approx(0.8671, abs=2e-3)
    assert all(c.stable for c in line)
    # the predictor's program (the IFT tangent) is one for every parameter name: the
    # second step, at other values, ran the first step's (none new if this process
    # had it)
    assert cycles.TRACES["tangent"] + cycles.LOADS["tangent"] - programs <= 1
    # over a grid the legs run side by side in threads: the same bits as one by one
    from ultmodel_jax.cycles import continue_grid

    xs, ls = [2.5, 2.51], [0.049, 0.05, 0.051]
    one = continue_grid(c0, xs, ls, STABLE_P, S, threads=1)
    two = continue_grid(c0, xs, ls, STABLE_P, S, threads=2)
    assert int(one.converged.sum()) >= 4
    for v in one.data_vars:
        np.testing.assert_array_equal(one[v].values, two[v].values)
    with pytest.raises(ValueError, match="threads must be at least 1, got 0"):
        continue_grid(c0, xs, ls, STABLE_P, S, threads=0)


def test_new_values_do_not_recompile_newton(cycle):
    # Newton's program depends on the section and the solver options, not on the
    # parameter or set-point values (arrays) or the guess
    from ultmodel_jax import cycles

    n = cycles.TRACES["newton"]
    c2 = find_limit_cycle(u.Params(c=3810.0, K=0.16), u.Setpoints(2.55, 0.051),
                          z0=cycle.z)
    assert c2.result == CycleResult.CONVERGED
    assert n + cycles.LOADS["newton"] >= 1 and cycles.TRACES["newton"] == n


def test_the_multi_start_search_runs_newtons_program_for_any_number_of_starts(cycle):
    # the search runs each start through the one Newton program of a single solve: a
    # start at the cycle gives it bit for bit, and no number of starts compiles
    from ultmodel_jax import cycles

    n, programs = cycles.TRACES["newton"], len(cycles._COMPILED)
    for k in (1, 2):
        found = find_cycles(P, S, n_starts=k, guesses=[GUESS])
        same = [c for c in found if np.array_equal(c.z, cycle.z)]
        assert len(same) == 1 and np.array_equal(same[0].multipliers, cycle.multipliers)
    assert cycles.TRACES["newton"] == n and len(cycles._COMPILED) == programs


def test_the_multi_start_search_in_threads_gives_the_bits_of_one_after_the_other(cycle):
    # the starts run in threads (one per core by default): the same
    # bits, NaNs and result codes of the starts that fail included, as one by one
    from ultmodel_jax import cycles
    from ultmodel_jax.solver import with_defaults

    p, s, t, opts = with_defaults(P, S, None, None)
    Z0 = np.concatenate([np.asarray(GUESS, float)[None],
                         cycles._wide_guesses(3, p, s, np.random.default_rng(1))])
    one = cycles._solve_multi_newton(Z0, p, s, t, "apex", opts, 1e-11, 30, threads=1)
    many = cycles._solve_multi_newton(Z0, p, s, t, "apex", opts, 1e-11, 30, threads=3)
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(many),
                    strict=True):
        assert np.asarray(a).shape[0] == 4
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.array_equal(np.asarray(one.z)[0], cycle.z)
    with pytest.raises(ValueError, match="threads must be at least 1"):
        cycles._solve_multi_newton(Z0, p, s, t, "apex", opts, 1e-11, 30, threads=0)
    with pytest.raises(ValueError, match="n_starts must be at least 1"):
        find_cycles(P, S, n_starts=0)
