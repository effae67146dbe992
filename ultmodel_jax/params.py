"""Model parameters, controller set-points and fall thresholds (docs/model.md).

Every number is an array leaf of an `eqx.Module` pytree: it can be swept, vmapped and
differentiated, and a new value never recompiles. Choices (solver, step budgets) are
Python values and live in `ultmodel_jax.solver.SolverOptions`.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import terrain as _terrain
from .terrain import Terrain, one_ground


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


class Params(eqx.Module):
    """Body and controller parameters of the ULT-model (Table I of the paper).

    Units are SI; angles in radians (`phi0` defaults to 70 deg = 1.2217 rad).
    `b_leg` is the optional swing-leg damper of docs/model.md (0 = the paper's model).
    """

    m_c: jax.Array = eqx.field(converter=_f64, default=80.0)  # kg, trunk mass
    m_f: jax.Array = eqx.field(converter=_f64, default=3.4)  # kg, point foot mass
    J: jax.Array = eqx.field(converter=_f64, default=5.0)  # kg m^2, trunk inertia
    d: jax.Array = eqx.field(converter=_f64, default=0.1)  # m, CoM to hip
    l0: jax.Array = eqx.field(converter=_f64, default=1.0)  # m, leg rest length
    k: jax.Array = eqx.field(converter=_f64, default=21000.0)  # N/m, leg stiffness
    g: jax.Array = eqx.field(converter=_f64, default=9.81)  # m/s^2, gravity
    c: jax.Array = eqx.field(converter=_f64, default=1900.0)  # Nm/rad, swing stiffness
    b: jax.Array = eqx.field(converter=_f64, default=80.37)  # Nms/rad, swing damping
    phi0: jax.Array = eqx.field(converter=_f64, default=math.radians(70.0))  # rad
    K: jax.Array = eqx.field(converter=_f64, default=0.15)  # rad/(m/s), AoA gain
    d_vpp: jax.Array = eqx.field(converter=_f64, default=0.25)  # m, VPP above CoM
    delta: jax.Array = eqx.field(converter=_f64, default=0.0)  # rad, VPP offset angle
    b_leg: jax.Array = eqx.field(converter=_f64, default=0.0)  # N s/m, swing leg damper

    @classmethod
    def preset(cls, name: str) -> Params:
        """Table I's body with the named gain preset's gains (`ultmodel_jax.presets`:
        `paper` and the certified tuned sets, each with its certified set-point)."""
        from .presets import get

        return get(name).params(cls())


class Setpoints(eqx.Module):
    """Controller set-points swept by the paper: desired speed and leg retraction."""

    xd_c_des: jax.Array = eqx.field(converter=_f64, default=5.0)  # m/s
    l0_des: jax.Array = eqx.field(converter=_f64, default=0.087)  # m, swing retraction


class Thresholds(eqx.Module):
    """Fall conditions of docs/model.md, transitions and falls (each one is a parameter),
    and the ground they are measured from: `terrain` (`ultmodel_jax.terrain.Terrain`,
    default flat at 0, the paper's ground; not one of the named numbers
    `THRESHOLD_NAMES`)."""

    y_c_min: jax.Array = eqx.field(converter=_f64, default=0.5)  # m, lowest trunk CoM
    theta_max: jax.Array = eqx.field(converter=_f64, default=1.2)  # rad, |theta| limit
    t_phase_max: jax.Array = eqx.field(converter=_f64, default=2.0)  # s, longest phase
    t_phase_min: jax.Array = eqx.field(converter=_f64, default=0.005)  # s, shortest
    terrain: Terrain = eqx.field(default_factory=Terrain.flat)


# name -> (predicate on a float, allowed range in words)
_POSITIVE = (lambda v: v > 0, "> 0")
_NONNEG = (lambda v: v >= 0, ">= 0")
_ANY = (lambda v: True, "any finite value")
_RULES: dict[str, tuple] = {
    "m_c": _POSITIVE,
    "m_f": _POSITIVE,
    "J": _POSITIVE,
    "d": _NONNEG,
    "l0": _POSITIVE,
    "k": _POSITIVE,
    "g": _NONNEG,
    "c": _NONNEG,
    "b": _NONNEG,
    "phi0": (lambda v: 0 < v < math.pi, "in (0, pi) rad"),
    "K": _ANY,
    "d_vpp": _ANY,
    "delta": (lambda v: -math.pi / 2 < v < math.pi / 2, "in (-pi/2, pi/2) rad"),
    "b_leg": _NONNEG,
    "xd_c_des": _ANY,
    "y_c_min": _NONNEG,
    "theta_max": (lambda v: 0 < v <= math.pi, "in (0, pi] rad"),
    "t_phase_max": _POSITIVE,
    "t_phase_min": _NONNEG,
}

PARAM_NAMES = tuple(f.name for f in dataclasses.fields(Params))
SETPOINT_NAMES = tuple(f.name for f in dataclasses.fields(Setpoints))
THRESHOLD_NAMES = tuple(f.name for f in dataclasses.fields(Thresholds)
                        if f.name != "terrain")
ALL_NAMES = PARAM_NAMES + SETPOINT_NAMES + THRESHOLD_NAMES


def take_cells(thresholds: Thresholds, take) -> Thresholds:
    """`take` (a function of one array, e.g. an index into its cell axis) applied to
    every per-cell leaf of `thresholds`; a ground without a cell axis, the one ground
    of every cell (`terrain.one_ground`), stays as it is."""
    if one_ground(thresholds.terrain):
        return dataclasses.replace(thresholds, **{f: take(getattr(thresholds, f))
                                                  for f in THRESHOLD_NAMES})
    return jax.tree_util.tree_map(take, thresholds)


def stack_rows(objs):
    """One `Params` (or `Setpoints`) whose fields hold the values of `objs`, one row
    each (numpy arrays; the sweep engine's per-row parameters)."""
    objs = list(objs)
    names = tuple(f.name for f in dataclasses.fields(objs[0]))
    return type(objs[0])(**{f: np.asarray([float(getattr(o, f)) for o in objs])
                            for f in names})


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_leaf(name: str, value, allowed_shape=()) -> None:
    if not _is_concrete(value):
        return
    arr = np.asarray(value)
    if arr.shape != allowed_shape:
        raise ValueError(
            f"parameter {name!r} must be a scalar (shape {allowed_shape}), got shape "
            f"{arr.shape}; use vmap or a sweep to evaluate several values"
        )
    v = float(arr)
    if not math.isfinite(v):
        raise ValueError(f"parameter {name!r} must be finite, got {v}")
    pred, words = _RULES.get(name, _ANY)
    if not pred(v):
        raise ValueError(f"parameter {name!r} must be {words}, got {v}")


def validate(params: Params, setpoints: Setpoints, thresholds: Thresholds) -> None:
    """Raise `ValueError` naming the first invalid field and its allowed range.

    Traced values (inside `jit`/`vmap`) cannot be checked and are skipped; validation
    happens at the public boundary where values are concrete.
    """
    if not isinstance(params, Params):
        raise ValueError(f"params must be a Params, got {type(params).__name__}")
    if not isinstance(setpoints, Setpoints):
        raise ValueError(f"setpoints must be a Setpoints, got {type(setpoints).__name__}")
    if not isinstance(thresholds, Thresholds):
        raise ValueError(
            f"thresholds must be a Thresholds, got {type(thresholds).__name__}"
        )
    for obj, names in ((params, PARAM_NAMES), (setpoints, SETPOINT_NAMES),
                       (thresholds, THRESHOLD_NAMES)):
        for name in names:
            _check_leaf(name, getattr(obj, name))
    _terrain.validate(thresholds.terrain)
    l0, l0_des = params.l0, setpoints.l0_des
    if _is_concrete(l0) and _is_concrete(l0_des):
        _check_leaf("l0_des", l0_des)
        if not (0.0 <= float(l0_des) < float(l0)):
            raise ValueError(
                f"parameter 'l0_des' must be in [0, l0) = [0, {float(l0)}) m, got "
                f"{float(l0_des)}"
            )
    tmin, tmax = thresholds.t_phase_min, thresholds.t_phase_max
    if _is_concrete(tmin) and _is_concrete(tmax) and not float(tmin) < float(tmax):
        raise ValueError(
            f"parameter 't_phase_min' must be < t_phase_max = {float(tmax)} s, got "
            f"{float(tmin)}"
        )


def validate_state(state, name: str = "state", size: int = 10) -> None:
    """Check a state (or reduced coordinate) vector: right shape, all finite."""
    if not _is_concrete(state):
        return
    arr = np.asarray(state, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")


def with_values(
    params: Params,
    setpoints: Setpoints,
    thresholds: Thresholds | None = None,
    **values,
):
    """Return copies of `(params, setpoints, thresholds)` with named fields replaced.

    Unknown names raise `ValueError` listing the allowed ones.
    """
    thresholds = Thresholds() if thresholds is None else thresholds
    p, s, t = {}, {}, {}
    for name, value in values.items():
        if name in PARAM_NAMES:
            p[name] = value
        elif name in SETPOINT_NAMES:
            s[name] = value
        elif name in THRESHOLD_NAMES:
            t[name] = value
        else:
            raise ValueError(
                f"unknown parameter {name!r}; allowed: {', '.join(ALL_NAMES)}"
            )
    return (
        dataclasses.replace(params, **p),
        dataclasses.replace(setpoints, **s),
        dataclasses.replace(thresholds, **t),
    )


def as_dict(params: Params, setpoints: Setpoints, thresholds: Thresholds) -> dict:
    """All named values as plain floats (for JSON, netCDF attributes, reports)."""
    out = {}
    for obj, names in ((params, PARAM_NAMES), (setpoints, SETPOINT_NAMES),
                       (thresholds, THRESHOLD_NAMES)):
        for name in names:
            out[name] = float(np.asarray(getattr(obj, name)))
    return out
