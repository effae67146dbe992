"""Cost of the exact Jacobian of the apex return map (jax.jacfwd through the event-
handled solves) against one map evaluation and against central differences (18 map
evaluations), measured in the same run on a stable cycle (c = 3800 Nm/rad, d_VPP = 0.1
m, (xd_c_des, l0_des) = (2.5, 0.05)).

    python sweeps/jacobian_benchmark.py [--json] [--repeat 20]
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import ultmodel_jax as u
    from ultmodel_jax.return_maps import apex_map
    from ultmodel_jax.starts import STABLE_GUESS  # the stable cycle of docs/cycles.md

    p, s = u.Params(c=3800.0, d_vpp=0.1), u.Setpoints(2.5, 0.05)
    z = jnp.asarray(STABLE_GUESS)
    f = jax.jit(lambda zz: apex_map(zz, p, s).z)
    jac = jax.jit(jax.jacfwd(lambda zz: apex_map(zz, p, s).z))
    h = 1e-6
    E = jnp.eye(9) * h
    fd = jax.jit(lambda zz: jax.vmap(lambda e: (apex_map(zz + e, p, s).z
                                                - apex_map(zz - e, p, s).z) / (2 * h))(E).T)

    def timed(fn):
        t = time.perf_counter()
        jax.block_until_ready(fn(z))
        compile_s = time.perf_counter() - t
        t = time.perf_counter()
        for _ in range(args.repeat):
            r = fn(z)
        jax.block_until_ready(r)
        return (time.perf_counter() - t) / args.repeat, compile_s, r

    t_map, c_map, _ = timed(f)
    t_jac, c_jac, J = timed(jac)
    t_fd, c_fd, D = timed(fd)
    serial_fd = 18 * t_map
    out = {
        "map_ms": 1e3 * t_map,
        "jacfwd_ms": 1e3 * t_jac,
        "central_differences_vmapped_ms": 1e3 * t_fd,
        "central_differences_serial_ms": 1e3 * serial_fd,
        "jacfwd_over_map": t_jac / t_map,
        "serial_fd_over_jacfwd": serial_fd / t_jac,
        "max_abs_jacfwd_minus_fd": float(np.max(np.abs(np.asarray(J) - np.asarray(D)))),
        "compile_s": {"map": c_map, "jacfwd": c_jac, "fd": c_fd},
        "repeat": args.repeat,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:34s} {v}")


if __name__ == "__main__":
    main()
