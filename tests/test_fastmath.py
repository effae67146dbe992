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
