"""A sweep's results as an xarray Dataset and its netCDF file (schema:
docs/sweeps.md): `to_dataset`, `write_dataset` (temporary file, then an atomic
rename), `open_sweep` (refuses a partial run)."""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING

import diffrax
import jax
import numpy as np

from . import __version__
from .dynamics import STATE_NAMES
from .params import as_dict
from .results import RESULT_LABELS

if TYPE_CHECKING:
    from .sweep import SweepSpec


def versions() -> dict:
    import equinox
    import optimistix

    return {"ultmodel_jax": __version__, "jax": jax.__version__,
            "diffrax": diffrax.__version__, "equinox": equinox.__version__,
            "optimistix": optimistix.__version__, "numpy": np.__version__}


def to_dataset(spec: SweepSpec, results: dict):
    import xarray as xr

    from .sweep import UNITS  # (the grid spec's units; imported here: no cycle)

    dims = tuple(n for n, _ in spec.axes)
    shape = spec.shape
    coords = {n: (n, v, {"units": UNITS.get(n, "")}) for n, v in spec.axes}
    coords["state"] = ("state", list(STATE_NAMES))
    codes = sorted(RESULT_LABELS)
    ds = xr.Dataset(
        {
            "steps_to_fall": (dims, results["steps"].reshape(shape).astype(np.int32),
                              {"long_name": f"steps completed before a fall (max "
                                            f"{spec.n_steps})"}),
            "result": (dims, results["result"].reshape(shape).astype(np.int32),
                       {"long_name": "why the run stopped",
                        "flag_values": np.array(codes, np.int32),
                        "flag_meanings": " ".join(RESULT_LABELS[c] for c in codes)}),
            "apex_state": (dims + ("state",), results["apex_x"].reshape(shape + (10,)),
                           {"long_name": "last apex state of a step (NaN: none)"}),
            "apex_phi_d": (dims, results["apex_phi_d"].reshape(shape),
                           {"long_name": "phi_d at the last apex", "units": "rad"}),
            "t_end": (dims, results["t_end"].reshape(shape),
                      {"long_name": "time at which the run ended", "units": "s"}),
        },
        coords=coords,
    )
    attrs = {"title": "ULT-model steps-to-fall map", "complete": 1,
             "n_steps": spec.n_steps, "start": spec.start,
             "start_state": json.dumps(None if spec.state is None else
                                       [float(x) for x in spec.state]),
             "axes": " ".join(dims), "config": json.dumps(spec.config(), sort_keys=True),
             "versions": json.dumps(versions(), sort_keys=True),
             "result_codes": json.dumps({RESULT_LABELS[c]: c for c in codes})}
    attrs["terrain"] = spec.thresholds.terrain.describe()
    for k, v in as_dict(spec.params, spec.setpoints, spec.thresholds).items():
        attrs[f"param_{k}"] = v
    for k, v in spec.opts.describe().items():
        attrs[f"solver_{k}"] = v
    for k, v in versions().items():
        attrs[f"version_{k}"] = v
    ds.attrs.update(attrs)
    return ds


def write_dataset(ds, out: str):
    """Write atomically (temporary file, then rename): `out` exists only when whole.
    netCDF3 through SciPy, which writes byte-identical files for identical data."""
    tmp = out + ".tmp"
    ds.to_netcdf(tmp, engine="scipy", format="NETCDF3_64BIT")
    os.replace(tmp, out)


def open_result(path: str, *, kind: str, command: str, title: str, variable: str):
    """Open a finished result file written by `ultmodel <command>` (refuses a missing,
    partial, unreadable or foreign one with a clear message). Shared by `open_sweep`
    and `atlas.open_atlas`."""
    import xarray as xr

    if not os.path.exists(path):
        if os.path.isdir(path + ".parts"):
            raise ValueError(f"{path} is not complete (partial results in {path}.parts); "
                             f"rerun the same {command} command to finish it")
        raise ValueError(f"no such {kind} file: {path}")
    if os.path.isdir(path):
        raise ValueError(f"{path} is a directory, not a {kind} file")
    try:
        ds = xr.open_dataset(path, engine="scipy").load()
    except Exception as e:  # noqa: BLE001  (xarray/SciPy raise many kinds)
        raise ValueError(f"{path} is not a netCDF {kind} file written by `ultmodel "
                         f"{command}` (unreadable: truncated, or another format; "
                         f"{type(e).__name__})") from None
    if ds.attrs.get("title") != title or variable not in ds:
        raise ValueError(f"{path} is not a {kind} file written by `ultmodel {command}`")
    if int(ds.attrs.get("complete", 0)) != 1:
        raise ValueError(f"{path} is not a complete ultmodel {kind} (a partial file)")
    return ds


def open_sweep(path: str):
    """Open a finished sweep file (refuses a partial one)."""
    return open_result(path, kind="sweep", command="sweep",
                       title="ULT-model steps-to-fall map", variable="steps_to_fall")
