"""Pipelines: several library calls chained into one job, for the command line and for
scripts. `tune_gait` is `ultmodel tune`: find the cycle at the given gains, optionally
screen the gains globally (`screen.screen_and_tune`), tune by gradient steps
(`tuning.tune_gains`) and check the result by simulation from the perturbed apex
(`perturbation.survival_check`)."""

from __future__ import annotations

import dataclasses

from .params import Params, Setpoints, Thresholds


class NoCycleError(ValueError):
    """The pipeline found no cycle to start from (a result, not a usage error)."""


@dataclasses.dataclass
class GaitTuning:
    """What `tune_gait` did: the tuning run, the screen's summary (None without a
    screen) and the perturbed-start check (None when not run)."""

    result: object  # tuning.TuneResult
    screen: dict | None
    check: dict | None

    def as_json(self) -> dict:
        out = self.result.as_json()
        if self.screen is not None:
            out["screen"] = self.screen
        if self.check is not None:
            out["check"] = self.check
        return out


def tune_gait(params: Params, setpoints: Setpoints, thresholds: Thresholds | None = None,
              *, gains, objective=None, section: str = "apex", z0=None,
              n_starts: int = 64, seed: int = 0, screen: int = 0,
              screen_candidates: int = 5, check_steps: int = 100,
              perturbation: float = 0.075, iterations=None, max_iterations: int = 300,
              learning_rate: float | None = None, target_radius: float | None = None,
              progress=None, screen_progress: bool = False, log=None,
              keep_certified: bool = False) -> GaitTuning:
    """Tune `gains` to a stable cycle at `setpoints` (the `ultmodel tune` job).

    The start is the cycle near `z0`, or the least unstable cycle a multi-start Newton
    finds (`n_starts`, `seed`; apex section only). With `screen > 0` gain sets, a global
    screen comes first and the gradient steps start from the best screened cycles
    (`screen_candidates` at most). `check_steps > 0`: simulate that many steps from
    the cycle's apex lowered by `perturbation`, before and after (apex section).
    `progress(step)` is called after every optimiser step; `screen_progress` shows
    the screen's progress bar; `log(message)` gets a line per screened candidate
    tried. `keep_certified` (`tune_gains`; no screen): every step stays a certified
    gait. Raises `ValueError` on bad input, `NoCycleError` when there is no cycle to
    start from."""
    from .cycles import find_cycles, find_limit_cycle
    from .perturbation import survival_check
    from .screen import DEFAULT_BOX, screen_and_tune
    from .tuning import Objective, check_gain_names, cycle_speed, tune_gains

    thresholds = Thresholds() if thresholds is None else thresholds
    if screen < 0:
        raise ValueError(f"screen must be >= 0 gain sets, got {screen}")
    if screen and section != "apex":
        raise ValueError("the screen runs on the apex section; use section 'apex' or no "
                         "screen")
    if keep_certified and screen:
        raise ValueError("keep_certified tunes from a certified cycle: give its gains and "
                         "run no screen (screen=0)")
    if screen_candidates < 1:
        raise ValueError(f"screen_candidates must be >= 1, got {screen_candidates}")
    gains = check_gain_names(gains)  # before the screen runs, not after it
    if screen and not any(g in DEFAULT_BOX for g in gains):
        raise ValueError(f"the screen varies gains of {', '.join(DEFAULT_BOX)}; the tuned "
                         f"gains name none of them (or run no screen)")
    objective = Objective() if objective is None else objective
    if isinstance(objective, str):
        objective = Objective.parse(objective, perturbation=perturbation)
    kw = dict(iterations=iterations, max_iterations=max_iterations)
    if learning_rate is not None:
        kw["learning_rate"] = learning_rate
    if target_radius is not None:
        kw["target_radius"] = target_radius
    where = f"xd_c_des={float(setpoints.xd_c_des)}, l0_des={float(setpoints.l0_des)}"
    if z0 is None:
        if section != "apex":
            raise ValueError("without z0 the cycle search runs on the apex section; give "
                             "z0 for the touchdown and lift-off sections")
        found = find_cycles(params, setpoints, thresholds, n_starts=n_starts, seed=seed)
        if not found:
            raise NoCycleError(f"no cycle found at {where} by {n_starts} starts; give z0")
        z0 = found[0].z  # the least unstable
    summary = None
    if screen:
        c0 = find_limit_cycle(params, setpoints, thresholds, z0=z0)
        if c0.result.label != "converged":
            raise NoCycleError(f"no cycle at the given gains from z0 ({c0.result.label})")
        v0 = cycle_speed(c0.z, params, setpoints, thresholds)
        res, summary = screen_and_tune(
            params, setpoints, thresholds, gains=gains, objective=objective,
            before=(c0, v0), n_samples=screen, seed=seed, candidates=screen_candidates,
            check_steps=check_steps, perturbation=perturbation, progress=screen_progress,
            tune_progress=progress, log=log, **kw)
        if res is None:
            why = f"{summary['survivors']} survivors"
            if summary.get("posture_filter") is not None:
                why += (f", none with a posture within {summary['posture_filter']['slack']}"
                        f" rad of the posture band")
            raise NoCycleError(f"the screen of {screen} gain sets found no cycle to tune "
                               f"from ({why}); try a larger screen or another seed")
    else:
        res = tune_gains(params, setpoints, thresholds, z0=z0, gains=gains,
                         objective=objective, section=section, progress=progress,
                         keep_certified=keep_certified, **kw)
    check = None
    if check_steps > 0 and section == "apex":
        check = {
            "perturbation": perturbation, "n_steps": check_steps,
            "before": survival_check(res.cycle_before.z, params, setpoints, thresholds,
                                     fraction=perturbation, n_steps=check_steps),
            "after": survival_check(res.cycle_after.z, res.params, res.setpoints,
                                    thresholds, fraction=perturbation,
                                    n_steps=check_steps)}
    return GaitTuning(res, summary, check)
