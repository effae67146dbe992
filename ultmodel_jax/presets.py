"""Named gain presets: the paper's Table I and the certified gain sets found by tuning.

Each preset is a full set of controller gains (`tuning.GAIN_NAMES`) on Table I's body,
the set-point at which that gait was certified (a Newton fixed point with
max |lambda| <= 0.9, mean speed within 2 % of `xd_c_des`, 100 steps survived from the
apex lowered by 7.5 %), that cycle's apex point `z` (a start for Newton) and where it
came from. `Params.preset(name)` gives the parameters; `--preset NAME` on the command
line. The tests re-certify every preset at its set-point (tests/test_presets.py).
"""

from __future__ import annotations

import dataclasses

from .params import Params


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named gain set and the set-point `(xd_c_des, l0_des)` it was certified at."""

    name: str
    setpoint: tuple | None  # (xd_c_des, l0_des); None: not certified anywhere (paper)
    gains: dict
    z: tuple | None  # the certified cycle's apex point (section coordinates)
    source: str

    def params(self, base: Params | None = None) -> Params:
        """`base` (default Table I) with this preset's gains."""
        base = Params() if base is None else base
        return dataclasses.replace(base, **self.gains)


# Table I's gains from the field defaults: no array at import (a multi-process sweep
# must initialise jax.distributed before any JAX backend exists)
_PAPER = {f.name: float(f.default) for f in dataclasses.fields(Params)}
PRESETS = {
    "paper": Preset(
        name="paper", setpoint=None,
        gains={n: _PAPER[n] for n in ("c", "b", "K", "phi0", "d_vpp", "delta",
                                      "b_leg")},
        z=None,
        source="Table I of the paper (no stable gait of the consistent model; "
               "docs/model.md)"),
    "tuned_5.0_0.087": Preset(
        name="tuned_5.0_0.087", setpoint=(5.0, 0.087),
        gains={
            "c": 1776.118485179731,
            "b": 104.64538795011386,
            "K": 0.17149727769961104,
            "phi0": 1.3018251193917931,
            "d_vpp": 0.16170006518781316,
            "delta": 0.5547250412319223,
            "b_leg": 640.622374238753,
        },
        z=(1.08468852194979, 0.23924893535999434, 0.0974057449767756,
           -0.06745725985376362, 5.0719047136421755, 7.1046142991227255,
           0.6930871641042743, 1.0670368821428515, 1.2748198190735982),
        source="screen + gradient steps; docs/tuning/tune_screen_5.0_0.087.json"),
    "tuned_4.6_0.091": Preset(
        name="tuned_4.6_0.091", setpoint=(4.6, 0.091),
        gains={
            "c": 5521.196512279803,
            "b": 98.4645694695576,
            "K": 0.16553430289292284,
            "phi0": 1.328315008792095,
            "d_vpp": 0.19101419279259116,
            "delta": 0.6094027134644482,
            "b_leg": 113.33789621573324,
        },
        z=(1.0697129437397699, 0.24259436988173297, 0.08908793038920065,
           -0.17817728662534416, 4.702415479604457, 2.457240987644544,
           -1.7546843713351916, -2.0206511683368964, 1.3252561811084544),
        source="screen + gradient steps; docs/tuning/tune_screen_4.6_0.091.json"),
    "tuned_4.0_0.08": Preset(
        name="tuned_4.0_0.08", setpoint=(4.0, 0.08),
        gains={
            "c": 6242.331237702318,
            "b": 282.00218292472977,
            "K": 0.1874872806746482,
            "phi0": 1.362466857972005,
            "d_vpp": 0.21410048177074414,
            "delta": 0.6204896844882165,
            "b_leg": 286.6708461577348,
        },
        z=(1.0557195015261724, 0.1613354037000498, 0.04658018219014847,
           -0.23984805251153749, 3.991152148670389, 5.873342118552178,
           0.38007212398750106, 0.9562711978263331, 1.3504039234251002),
        source="screen + gradient steps; docs/tuning/tune_screen_4.0_0.08.json"),
    "upright_5.0_0.087": Preset(
        name="upright_5.0_0.087", setpoint=(5.0, 0.087),
        gains={
            "c": 3821.883095568782,
            "b": 265.237131235973,
            "K": 0.08059533471720001,
            "phi0": 1.1969687846491375,
            "d_vpp": 0.05200334289891276,
            "delta": 0.4931150117288219,
            "b_leg": 247.13260818759653,
        },
        z=(1.420943668376174, 0.31907682922734537, 0.47309694505215255,
           0.16334700805382033, 5.107072313239902, 5.227485067357144,
           0.03492222928167333, -0.22850858520293002, 1.18804088228251),
        source="upright-trunk homotopy; docs/tuning/upright_5.0_0.087.json"),
    "upright_4.6_0.091": Preset(
        name="upright_4.6_0.091", setpoint=(4.6, 0.091),
        gains={
            "c": 4014.755156911872,
            "b": 183.03607459963914,
            "K": 0.08342849374310117,
            "phi0": 1.231846430610289,
            "d_vpp": 0.06537731561859147,
            "delta": 0.44648283773142894,
            "b_leg": 222.93528065507206,
        },
        z=(1.3700608410867363, 0.2953419887623238, 0.41415625264996403,
           0.09537304636189509, 4.635646568051388, 4.657512323048886,
           -0.003032256626177403, -0.26027661727932244, 1.22888564536426),
        source="upright-trunk homotopy; docs/tuning/upright_4.6_0.091.json"),
    "screen_4.6_0.06": Preset(
        name="screen_4.6_0.06", setpoint=(4.6, 0.06),
        gains={
            "c": 3343.487073959893,
            "b": 222.30715260074547,
            "K": 0.11333792754045154,
            "phi0": 1.23588709389033,
            "d_vpp": 0.13839884284145496,
            "delta": 0.33192382621865246,
            "b_leg": 945.4961197618819,
        },
        z=(1.145104746126361, 0.25821550358772527, 0.1426894915827881,
           0.12558148402836125, 4.589560717588013, 5.38102158869786,
           0.3176602903148337, 0.2046900658495982, 1.233666580443312),
        source="the atlas's global screen + gradient steps, below the continuation's "
               "boundary; docs/atlas/screen_demo.nc"),
    "screen_4.2_0.06": Preset(
        name="screen_4.2_0.06", setpoint=(4.2, 0.06),
        gains={
            "c": 5370.047919760636,
            "b": 330.9875889751726,
            "K": 0.08340331040526384,
            "phi0": 1.2711660112861807,
            "d_vpp": 0.19695241945402409,
            "delta": 0.31850617890207494,
            "b_leg": 321.8698471479767,
        },
        z=(1.1069531011230587, 0.21195733639436407, 0.09201121745832766,
           0.04650481377096275, 4.211826950761269, 5.423534109660012,
           0.3229024176714077, 0.5340352961281116, 1.2663791066655772),
        source="the atlas's global screen + gradient steps, below the continuation's "
               "boundary; docs/atlas/screen_demo2.nc"),
    "upright_4.8_0.06": Preset(
        name="upright_4.8_0.06", setpoint=(4.8, 0.06),
        gains={
            "c": 4720.91068352512,
            "b": 156.92254054765104,
            "K": 0.09710090449699704,
            "phi0": 1.2121263595355831,
            "d_vpp": 0.07177108543768591,
            "delta": 0.47506088916489053,
            "b_leg": 240.0825414824716,
        },
        z=(1.2109890881435175, 0.3142561190069315, 0.23479523938335342,
           0.20571536839598148, 4.879763059634592, 4.894827101869377,
           -0.019405555284131043, -0.4139364543740537, 1.2044772023526888),
        source="the upright atlas continued below 0.07 (posture band); "
               "docs/atlas/upright_low.nc"),
}


def get(name: str) -> Preset:
    """The preset `name`; an unknown name is a `ValueError` listing the known ones."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; allowed: {', '.join(PRESETS)}")
    return PRESETS[name]


__all__ = ["PRESETS", "Preset", "get"]
