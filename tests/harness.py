"""The tests' in-process rig: bench/inprocess.py's drive and sarcd on one virtual bus (its
names are this module's, so a test imports its whole rig from here), a spy, and the judge of a
threaded run's tracking."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from bench.inprocess import (
    STALL_S,
    TOLERANT_DRIVE,
    daemon,
    daemon_config,
    drive,
    drives,
    new_channel,
)
from sarcd.frames.native import Protocol

__all__ = ["ADAPTIVE_AFTERMATH", "PATIENCE_S", "PROTO", "STALL_S", "TOLERANT_DRIVE", "Spy",
           "daemon", "daemon_config", "drive", "drives", "loaded_bound", "new_channel",
           "ran_clean", "run_report", "settled_rms", "settled_rows", "wait_until"]

PROTO = Protocol()

# The tests' patience for an event of another thread's (a sample, a fault, a count of the
# drive's, a state): generous, as this VM stalls a thread for over a second under load. Not a
# figure of the daemon, the link or the drive.
PATIENCE_S = 30.0


def refuse_sends(monkeypatch, bus: can.BusABC) -> None:
    """Every send on ``bus`` fails from now on, as a full transmit queue makes it fail."""
    def full(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Transmit buffer full")
    monkeypatch.setattr(bus, "send", full)


def wait_until(pred: Callable[[], bool], what: str, patience: float = PATIENCE_S) -> None:
    deadline = time.monotonic() + patience
    while not pred():
        assert time.monotonic() < deadline, f"{what}: not within {patience:g} s"
        time.sleep(0.005)


class Spy:
    """A third node on the bus that keeps every frame it sees."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def frames(self) -> list[tuple[str, dict[str, float]]]:
        return [(name, values) for name, _node, values in self.frames_by_node()]

    def frames_by_node(self) -> list[tuple[str, int, dict[str, float]]]:
        out = []
        while (msg := self.bus.recv(timeout=0)) is not None:
            try:
                out.append(PROTO.decode(msg.arbitration_id, bytes(msg.data)))
            except ValueError:
                continue
        return out


# How long a stall disturbs the adaptive law's tracking after it, per second the motor ran on a
# held command: the ``aftermath`` a caller may ask of ``settled_rows`` (tests/test_axes.py
# does). On the simulated timeline (tests/simrig.py), two axes at 250 Hz held for 76 ms (19
# slots) at 1.5-1.95 s left axis 1's RMS over [2, 4] s 1.4-5.7x its unstalled run on the rows
# 0.5 s after the stall, and 1.7-2.4x 1.0 s after a 40-76 ms one at 1.8 s (the adaptation takes
# the held motor's error in and unlearns it over seconds); 20 ms at 1.8-2.5 s left 0.8-1.4x.
# 25 s per second held: 1.9 s after 76 ms, 0.5 s after 20 ms.
ADAPTIVE_AFTERMATH = 25.0


def settled_rows(t: np.ndarray, period: float, since: float, settle: float = 0.05,
                 aftermath: float = 0.0) -> np.ndarray:
    """The rows from ``since`` on that lie clear of every stall: ``settle`` s after one, or
    ``aftermath`` s per second of the gap if that is more (skipped slots and missed cycles
    leave no row; one lone held cycle barely moves e, the drop tests show, so a stall is a gap
    of two periods or more); and not the row just before a gap, the cycle that ran late into
    it (stamped at its slot, carrying the stall's error)."""
    clear_from = np.full(len(t), -np.inf)
    gaps = np.flatnonzero(np.diff(t) > 2.5 * period) + 1
    for g in gaps:
        held = t[g] - t[g - 1] - period
        clear_from[g - 1:] = np.maximum(clear_from[g - 1:],
                                        t[g] + max(settle, aftermath * held))
    return (t >= since) & (t >= clear_from - 1e-9)  # rows on the period grid: to the ns


def settled_rms(cols: dict[str, np.ndarray], period: float, since: float,
                settle: float = 0.05, aftermath: float = 0.0) -> tuple[float, float]:
    """RMS of e over ``settled_rows``, and the share of the window from ``since`` they cover.
    A threaded run on a busy machine stalls now and then; this judges the law on what the
    loop actually executed."""
    t, e = cols["t"], cols["e"]
    keep = settled_rows(t, period, since, settle, aftermath)
    window = int(np.rint((t[-1] - since) / period)) + 1 if len(t) else 0
    if not keep.any():
        return float("nan"), 0.0
    return float(np.sqrt(np.mean(e[keep] ** 2))), float(keep.sum()) / max(window, 1)


# A run whose tracking is held to a simulator's figure is judged by what it executed (the
# share of its deadline slots that overran): under LOADED it ran the loop it was asked for; up
# to OVERLOADED each overrun adds a period to the feedback-to-command delay the rows after it
# carry, and the tracking bounds widen; beyond, fewer than three slots in four ran on time, and
# tracking is not judged there (the simulated-time tests judge the same code on every run).
# Two processes on the host or in the vcan guest, or threads of one (tests/test_axes.py).
# Beside a CPU hog the guest's converge run overran 7.6 % of its slots (J^ 2.90), the ODrive
# RTR run 35 % (RMS 5.8e-2 rad with 49 of 150 samples missing); on the host two axes at 500 Hz
# overran 11-19 % (axis 1 at 1.4-2.15x its simulation, against 1.04-1.28x at 0.9-2.1 %), and
# as threads of one process axis 1 tracked at 2.05x (bound 2x) on 78 % of its window settled.
LOADED = 0.05
OVERLOADED = 0.25


def overran_share(summary: dict) -> float:
    """Share of the run's deadline slots (cycles run plus slots skipped) that overran."""
    return summary["overruns"] / max(summary["cycles"] + summary["skipped_slots"], 1)


def loaded_bound(bound: float, summary: dict) -> float:
    """A tracking bound as a run is held to it: ``bound`` under LOADED of its slots
    overrun, twice it above (each overrun delays the rows after it by a period)."""
    return bound if overran_share(summary) < LOADED else 2 * bound


def tracking_judged(share: float, summary: dict, host: bool = False) -> bool:
    """Whether a run's tracking is judged: enough settled rows (``share`` from settled_rms)
    and, unless ``host`` (whose bound leaves room for any load seen), fewer than OVERLOADED of
    its slots overrun."""
    return share >= 0.25 and (host or overran_share(summary) < OVERLOADED)


def ran_clean(r: dict) -> bool:
    """Whether a two-process run (sarcd.rehearsal.rig.run_pair) ended as asked: exit 0, no
    fault, Stopped."""
    s = r["summary"]
    return r["sarcd_rc"] == 0 and s["faults"] == {} and s["state"] == "Stopped"


def run_report(r: dict, tail: int = 12) -> str:
    """What went wrong in a two-process run, for an assertion's message: how sarcd ended, its
    counts, and the last lines both processes logged (a summary's repr is cut by pytest
    before the fault it holds)."""
    s = r["summary"]
    keys = ("state", "fault", "fault_node", "fault_detail", "faults", "disarm_failed",
            "cycles", "overruns", "skipped_slots", "missed_feedback", "bad_frames")
    lines = [f"sarcd exit {r['sarcd_rc']}: " + ", ".join(f"{k}={s.get(k)!r}" for k in keys)]
    for name, path in r.get("logs", {}).items():
        text = Path(path).read_text().splitlines() if Path(path).exists() else ["(no log)"]
        lines += [f"--- {name}, last {tail} lines of {len(text)}:", *text[-tail:]]
    return "\n".join(lines)
