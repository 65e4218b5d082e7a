"""The time-series record: one row per control cycle, written as CSV by sarc-sim and sarcd.

Columns (units): t (s), qd (rad), qd_dot (rad/s), q (rad, as the controller measured it),
qdot (rad/s, as measured), i (A, commanded after the clamp), e (rad), r (rad/s), rho_hat (A),
the estimates under the laws' own names (sarcd.control.ESTIMATES: J_hat (A s^2/rad), Bk_hat
(A s/rad, (B+k_vis)^), tau_st_hat (A), psi1_hat..psi4_hat (A, A, A s/rad, A s^2/rad^2); NaN for
an estimate the law does not have), stuck (0/1, the controller's view),
saturated (0/1), and, only where the truth is known (the simulator; empty in sarcd):
q_true (rad), qdot_true (rad/s), friction (A), omega_abs (A, |residual| of eq. 14).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from sarcd.control import ESTIMATES
from sarcd.control.base import Output, Reference

COLUMNS = ("t", "qd", "qd_dot", "q", "qdot", "i", "e", "r", "rho_hat", *ESTIMATES, "stuck",
           "saturated", "q_true", "qdot_true", "friction", "omega_abs")


NO_TRUTH = (math.nan,) * 4  # q_true, qdot_true, friction, omega_abs: only a simulator knows


def row(t: float, ref: Reference, q: float, qdot: float, out: Output,
        est: Mapping[str, float], truth: tuple[float, ...] = NO_TRUTH) -> tuple[float, ...]:
    """One cycle's row in COLUMNS order, for the simulator and the daemon alike; an estimate
    the law does not have is NaN."""
    return (t, ref.q, ref.v, q, qdot, out.current, out.e, out.r, out.rho,
            *[est.get(k, math.nan) for k in ESTIMATES], float(out.stuck),
            float(out.saturated), *truth)


class Recorder:
    """Collects rows in memory (cheap per cycle) and hands them out as columns.

    With ``maxlen`` only the newest rows are kept, in a preallocated array used as a ring, so a
    daemon that runs for days neither grows nor allocates per cycle. (A deque of tuples did
    neither leak nor stay flat: 120 s at 1 kHz held 2.6 M float objects, ~140 MB, and the RSS
    crept up a further 16 MB over 8 minutes of churn.) Without it, every row is kept.
    """

    def __init__(self, maxlen: int | None = None) -> None:
        self.maxlen = maxlen
        self._rows: list[tuple[float, ...]] = []
        self._ring = np.empty((maxlen, len(COLUMNS))) if maxlen else None
        self._count = 0

    def __len__(self) -> int:
        return min(self._count, self.maxlen) if self.maxlen else len(self._rows)

    def add(self, row: tuple[float, ...]) -> None:
        if self._ring is None:
            self._rows.append(row)
        else:
            self._ring[self._count % self._ring.shape[0]] = row
        self._count += 1

    def columns(self) -> dict[str, np.ndarray]:
        if not len(self):
            return {c: np.zeros(0) for c in COLUMNS}
        if self._ring is None:
            data = np.asarray(self._rows, dtype=float)
        elif self._count <= self._ring.shape[0]:
            data = self._ring[:self._count]
        else:
            i = self._count % self._ring.shape[0]
            data = np.concatenate((self._ring[i:], self._ring[:i]))
        return {c: data[:, k].copy() for k, c in enumerate(COLUMNS)}


def write_csv(path: str | Path, cols: dict[str, np.ndarray]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        data = np.column_stack([cols[c] for c in COLUMNS])
        for row in data:
            w.writerow(["" if np.isnan(x) else f"{x:.9g}" for x in row])


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a record; raises ValueError naming the line on a malformed row."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: empty file, expected a header row") from None
        missing = [c for c in ("t", "qd", "q", "qdot", "i") if c not in header]
        if missing:
            raise ValueError(f"{path}:1: header lacks columns {missing}")
        rows = []
        for n, row in enumerate(reader, start=2):
            if len(row) != len(header):
                raise ValueError(f"{path}:{n}: expected {len(header)} fields, got {len(row)}")
            try:
                rows.append([float(x) if x != "" else np.nan for x in row])
            except ValueError as exc:
                raise ValueError(f"{path}:{n}: {exc}") from None
    data = np.asarray(rows, dtype=float).reshape(-1, len(header))
    return {c: data[:, k] for k, c in enumerate(header)}
