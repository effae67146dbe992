"""The vectorisable trig functions against numpy (accuracy in ulp) and their derivatives."""

import jax
import numpy as np
import pytest

from ultmodel_jax import fastmath as fm


def _ulp_error(got, ref):
    got, ref = np.asarray(got), np.asarray(ref)
    return np.max(np.abs(got - ref) / np.spacing(np.maximum(np.abs(ref), 1e-300)))


def test_sin_cos_within_one_ulp():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-10, 10, 100_000), rng.uniform(-1e-3, 1e-3, 1000),
                        [0.0, -0.0, np.pi / 2, np.pi, -np.pi / 4, 3 * np.pi / 4, 1e-300,
                         1e4]])
    assert _ulp_error(fm.sin(x), np.sin(x)) <= 1.0
    assert _ulp_error(fm.cos(x), np.cos(x)) <= 1.0


def test_atan2_within_two_ulp_in_every_quadrant():
    rng = np.random.default_rng(1)
    n = 100_000
    y = rng.normal(size=n) * rng.choice([1e-6, 1.0, 1e6], n)
    x = rng.normal(size=n) * rng.choice([1e-6, 1.0, 1e6], n)
    y = np.concatenate([y, [0.0, 1.0, -1.0, 0.0, 1.0, 1e-10, 1.0, -1.0]])
    x = np.concatenate([x, [1.0, 0.0, 0.0, -1.0, -1.0, -1.0, 1.0, -1.0]])
    got = np.asarray(fm.atan2(y, x))
    assert _ulp_error(got, np.arctan2(y, x)) <= 2.0
    assert np.all(np.abs(got) <= np.pi)


@pytest.mark.parametrize("v", [-2.3, -0.4, 0.0, 0.7, 1.9, 5.1])
def test_derivatives_exact(v):
    assert float(jax.grad(fm.sin)(v)) == pytest.approx(np.cos(v), rel=1e-15, abs=1e-16)
    assert float(jax.grad(fm.cos)(v)) == pytest.approx(-np.sin(v), rel=1e-15, abs=1e-16)
    y, x = np.sin(v) * 0.8, np.cos(v) * 0.8
    gy, gx = jax.grad(fm.atan2, argnums=(0, 1))(y, x)
    assert float(gy) == pytest.approx(x / (x * x + y * y), rel=1e-14)
    assert float(gx) == pytest.approx(-y / (x * x + y * y), rel=1e-14)
    # second derivatives (tuning differentiates twice) through the custom rules
    assert float(jax.grad(jax.grad(fm.sin))(v)) == pytest.approx(-np.sin(v), rel=1e-14,
                                                                  abs=1e-15)


def _engine_init_jaxpr():
    from ultmodel_jax import engine
    from ultmodel_jax.sweep import DEFAULT_OPTS, make_cells, make_spec

    spec = make_spec({"xd_c_des": [4.0, 5.0]}, n_steps=3)
    cells = make_cells(spec, np.arange(2))
    return str(jax.make_jaxpr(lambda c: engine.pool_init(c, 4, DEFAULT_OPTS))(cells))


def _map_jaxpr():
    import ultmodel_jax as u
    from ultmodel_jax.return_maps import apex_map

    z = np.asarray(u.PAPER_STATES["diamond"][0])[[1, 2, 3, 4, 5, 7, 8, 9]]
    z = np.concatenate([z, [1.2]])
    return str(jax.make_jaxpr(lambda zz: apex_map(zz).z)(z))


def test_trig_choice_is_static_and_thread_safe():
    # The engine traces with the polynomial sin/cos/atan2, everything else with the
    # library's; the choice is an argument passed down (`dynamics.trig_functions`),
    # not global state, so tracing the engine in one thread while another thread
    # traces a return map gives each the program it gets when traced alone.
    import threading

    engine_alone, map_alone = _engine_init_jaxpr(), _map_jaxpr()
    assert " sin " not in engine_alone and " atan2 " not in engine_alone
    assert " sin " in map_alone and " atan2 " in map_alone
    out, start = {}, threading.Barrier(2)

    def run_engine():
        start.wait()
        out["engine"] = _engine_init_jaxpr()

    def run_maps():
        start.wait()
        out["maps"] = [_map_jaxpr() for _ in range(3)]  # overlapping the engine's trace

    threads = [threading.Thread(target=run_engine), threading.Thread(target=run_maps)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert out["engine"] == engine_alone
    assert all(m == map_alone for m in out["maps"])


def test_unknown_trig_is_a_clear_error():
    from ultmodel_jax import dynamics as dyn

    with pytest.raises(ValueError, match="trig must be one of"):
        dyn.trunk_axis(0.1, "fast")
