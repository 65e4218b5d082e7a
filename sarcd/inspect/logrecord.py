"""A control record rebuilt from the frames of a session, so a CAN log plots like a record.

Each cycle is a Sync, the DriveFeedback that echoes its counter, and the enabled CurrentCommand
with the same counter. Time is sarcd's own: cycles since the first enabled command (the counter
unwrapped) times the period, not the frames' timestamps, whose jitter would show as error.
The reference is not on the wire; it is recomputed from the daemon's configured trajectory.
J^ and τ_st^ come from ControllerStatus at its low rate and are held between frames; the other
estimates and the plant's truth are not on the bus and stay empty (NaN).
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from sarcd.control import trajectory
from sarcd.inspect.decode import Decoded
from sarcd.plant.encoder import CountUnwrap, position_from_counts
from sarcd.results.record import COLUMNS


def from_frames(frames: Iterable[Decoded], node: int, counts_per_rev: int, period: float,
                traj: trajectory.TrajectorySpec) -> dict[str, np.ndarray]:
    ref_of = trajectory.make(traj)
    feedback: dict[int, dict[str, float]] = {}
    carried = ("J_hat", "tau_st_hat")  # ControllerStatus's signals are the record's columns
    est = dict.fromkeys(carried, math.nan)
    k: int | None = None
    last_counter = 0
    rows: list[dict[str, float]] = []
    unwrap = CountUnwrap()  # Position across its roll-over, as the link extends it
    for d in frames:
        if d.error is not None or d.node != node:
            continue
        v = d.values
        if d.name == "DriveFeedback":
            # Extended over every feedback in the order the frames came (stale ones too:
            # each is a real reading), not only the ones a command answered, which may lie
            # either side of a roll-over. A capture that starts mid-run starts its extension
            # where the capture does, so it can come out a whole span off the daemon's.
            feedback[int(v["Counter"])] = {**v, "Position": unwrap(int(v["Position"]))}
        elif d.name == "ControllerStatus":
            est = {k: v[k] for k in carried}
        elif d.name == "CurrentCommand" and v["Enable"]:
            fb = feedback.pop(int(v["Counter"]), None)
            if fb is None:
                continue  # a held command after a missed feedback: no new measurement
            c = int(v["Counter"])
            k = 0 if k is None else k + (c - last_counter) % 256
            last_counter = c
            t = k * period
            ref = ref_of(t)
            q = position_from_counts(fb["Position"], counts_per_rev)
            rows.append({"t": t, "qd": ref.q, "qd_dot": ref.v, "q": q, "qdot": fb["Velocity"],
                         "i": v["Current"], "e": q - ref.q, **est})
    return {c: np.array([r.get(c, math.nan) for r in rows], dtype=float) for c in COLUMNS}
