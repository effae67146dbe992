"""Result codes: why a step, a simulation, a return map or a sweep cell stopped.

Codes are plain `int32` arrays inside JAX programs (they vmap, scan and go to netCDF as
they are); `Result(code)` names them on the host. Failures are data: nothing raises
inside a run.
"""

from __future__ import annotations

import enum


class Result(enum.IntEnum):
    COMPLETED = 0
    NOT_RUN = 1
    TRUNK_LOW = 2
    HIP_BELOW_GROUND = 3
    TRUNK_TILT = 4
    MOVING_BACKWARDS = 5
    FLIGHT_TOO_LONG = 6
    STANCE_TOO_LONG = 7
    FLIGHT_TOO_SHORT = 8
    STANCE_TOO_SHORT = 9
    FOOT_STUCK = 10
    TOUCHDOWN_LEG_EXTENDED = 11
    SOLVER_FAILED = 12
    SOLVER_MAX_STEPS = 13
    INVALID_START = 14
    NO_APEX = 15
    FOOT_HIT_STEP = 16

    @property
    def label(self) -> str:
        """Lower-case name used in JSON and netCDF (`"trunk_low"`, ...)."""
        return self.name.lower()

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def is_fall(self) -> bool:
        return self not in (Result.COMPLETED, Result.NOT_RUN)


_MESSAGES = {
    Result.COMPLETED: "completed",
    Result.NOT_RUN: "not run (the simulation had already stopped)",
    Result.TRUNK_LOW: "fall: trunk CoM below y_c_min",
    Result.HIP_BELOW_GROUND: "fall: hip below the ground",
    Result.TRUNK_TILT: "fall: |theta| above theta_max",
    Result.MOVING_BACKWARDS: "fall: moving backwards (xd_c < 0) at touchdown",
    Result.FLIGHT_TOO_LONG: "fall: no touchdown within t_phase_max",
    Result.STANCE_TOO_LONG: "fall: no lift-off within t_phase_max",
    Result.FLIGHT_TOO_SHORT: "fall: flight shorter than t_phase_min (chattering)",
    Result.STANCE_TOO_SHORT: "fall: stance shorter than t_phase_min (chattering)",
    Result.FOOT_STUCK: "fall: foot cannot leave the ground at lift-off",
    Result.TOUCHDOWN_LEG_EXTENDED: "fall: touchdown with the leg at or beyond l0",
    Result.SOLVER_FAILED: "the ODE solver failed",
    Result.SOLVER_MAX_STEPS: "the ODE solver exceeded its step budget",
    Result.INVALID_START: "the start state is not a valid flight state (foot below "
    "ground)",
    Result.NO_APEX: "the flight had no apex (return map undefined)",
    Result.FOOT_HIT_STEP: "fall: the swinging foot hit a step up (it passed the step's "
    "edge below the new ground height)",
}

RESULT_LABELS = {int(r): r.label for r in Result}
