"""The progress store of a sweep: finished cells kept in memory and saved to
`FILE.nc.parts/` as they finish, read back by a rerun (resume), and the files that
let processes meet (`_touch`, `_wait_for`)."""

from __future__ import annotations

import os
import sys
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from .results import Result

if TYPE_CHECKING:
    from .sweep import SweepSpec


def _touch(path):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("done\n")
    os.replace(tmp, path)


def _wait_for(ready, what: str, poll: float = 0.2, say_every: float = 60.0):
    """Poll `ready()`; say on stderr what is awaited every `say_every` seconds."""
    t0 = last = time.monotonic()
    while not ready():
        time.sleep(poll)
        if time.monotonic() - last >= say_every:
            last = time.monotonic()
            print(f"waiting for {what} ({last - t0:.0f} s)", file=sys.stderr, flush=True)


def _save_npz(path, **arrays):
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


class _Progress:
    """The sweep's results and its progress folder `FILE.nc.parts` (if any): finished
    cells are kept in memory and written as `part_<process>_<n>.npz` files (cell ids
    and results) at most every `save_s` seconds or `save_cells` cells, atomically, so
    that a killed run loses at most what finished since."""

    def __init__(self, spec: SweepSpec, parts: str | None, pid: int, save_s: float,
                 save_cells: int):
        n = spec.n_cells
        self.results = {
            "steps": np.zeros(n, np.int32),
            "result": np.full(n, Result.NOT_RUN, np.int32),
            "apex_x": np.full((n, 10), np.nan),
            "apex_phi_d": np.full(n, np.nan),
            "t_end": np.full(n, np.nan),
        }
        self.done = np.zeros(n, bool)
        self.parts, self.pid = parts, pid
        self.save_s, self.save_cells = save_s, save_cells
        self.unsaved = []  # (ids, results) batches not yet written
        self.n_unsaved = 0
        self.last_save = time.monotonic()
        self.lock = threading.Lock()
        self.new = 0  # finished here since the last progress-bar update
        self.saves = 0

    def load_parts(self) -> int:
        """Read the finished cells of an interrupted run; returns how many. Files that
        cannot be read (a crash while one was written) are skipped: their cells run
        again."""
        count = 0
        for name in sorted(os.listdir(self.parts)):
            if not (name.startswith("part_") and name.endswith(".npz")):
                continue
            try:
                with np.load(os.path.join(self.parts, name)) as z:
                    ids = z["ids"]
                    res = {k: z[k] for k in self.results}
            except Exception:  # noqa: BLE001  (a partial file: its cells run again)
                continue
            new = ~self.done[ids]
            for k, v in res.items():
                self.results[k][ids[new]] = v[new]
            self.done[ids[new]] = True
            count += int(new.sum())
        self.saves = sum(n.startswith(f"part_{self.pid}_") for n in os.listdir(self.parts))
        return count

    def report(self, ids, res):
        with self.lock:
            for k, v in res.items():
                self.results[k][ids] = v
            self.done[ids] = True
            self.unsaved.append((ids, res))
            self.n_unsaved += len(ids)
            self.new += len(ids)

    def maybe_save(self, force=False):
        with self.lock:
            due = (self.n_unsaved >= self.save_cells
                   or time.monotonic() - self.last_save >= self.save_s)
            if self.parts is None or not self.unsaved or not (force or due):
                return
            batches, self.unsaved, self.n_unsaved = self.unsaved, [], 0
            self.last_save = time.monotonic()
            k = self.saves
            self.saves += 1
        ids = np.concatenate([b[0] for b in batches])
        res = {f: np.concatenate([b[1][f] for b in batches]) for f in self.results}
        _save_npz(os.path.join(self.parts, f"part_{self.pid}_{k:06d}.npz"), ids=ids,
                  **res)


