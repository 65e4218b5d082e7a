"""Fault injection: for each fault the drive emulator injects, what sarcd must do, with its
summary's counts checked against what was injected.

On the simulated timeline of tests/simrig.py at 250 Hz: sarcd's Daemon and the emulator's
DriveNode share one clock, so no scheduler stall adds misses of its own and every count is the
injection's. Ride through: rc 0, no fault, tracking as converged as without the injection.
Fault: rc 1, zero current with Enable 0 on every command from the fault on, the drive left
disabled.
"""

from __future__ import annotations

import can
import pytest

from drive_emulator.faults import FaultConfig
from sarcd.daemon import Daemon
from tests import simrig
from tests.busrig import commands, cycles
from tests.harness import daemon_config

RATE = 250.0
# The harness's tolerance (25 misses before FeedbackLost); the faulting cases inject more.
MAX_MISSED = 25
# RMS e over the last second of a clean 3 s run here is 5.5e-4 rad; the injections that ride
# through measured 5.3e-4 to 6.5e-4.
CONVERGED_RMS = 7e-4


def run(faults: FaultConfig, duration: float = 3.0, **cfg_kw) -> tuple[dict, dict, list]:
    r = simrig.run(daemon_config(RATE, max_missed_feedback=MAX_MISSED, **cfg_kw), faults=faults,
                   duration=duration)
    s = {**r.summary, "rc": r.rc, "drive_state": r.drive.state}
    return s, dict(r.drive.inject.injected), r.frames


def rides_through(s: dict) -> None:
    assert s["rc"] == 0 and s["faults"] == {} and s["state"] == "Stopped"
    assert s["rms_error_last_1s"] < CONVERGED_RMS


def faulted_safely(s: dict, frames: list, kind: str) -> None:
    """The fault's own command and every one after it: zero current, Enable 0."""
    assert s["rc"] == 1 and s["faults"] == {kind: 1} and s["state"] == "Fault"
    cmds = commands(frames)
    enabled = [i for i, c in enumerate(cmds) if c["Enable"] == 1]
    assert enabled, "the run never enabled the drive"
    after = cmds[enabled[-1] + 1:]
    assert len(after) >= 2  # trip()'s own frame, then shutdown()'s
    assert all(c["Enable"] == 0 and c["Current"] == 0.0 for c in after)
    # Each of the fault's frames on its own: trip() must not leave it to shutdown().
    assert s["drive_state"] == 0  # Enable 0 left the drive disabled, its fault cleared


def test_dropped_feedback_is_held_and_counted() -> None:
    s, inj, frames = run(FaultConfig(drop_fraction=0.02))
    rides_through(s)
    dropped = inj["dropped"]
    assert dropped >= 8 and s["missed_feedback"] == dropped
    held = [c for c in cycles(frames) if not c.answered and c.command is not None and
            c.command["Enable"] == 1]
    assert len(held) == dropped
    # Held means the previous set-point again, not zero: this motion never rests at 0 A.
    assert all(c.command["Current"] == c.before["Current"] for c in held)
    assert sum(abs(c.command["Current"]) > 0.05 for c in held) >= dropped - 1


def test_small_delay_rides_through_large_delay_faults() -> None:
    s, inj, _ = run(FaultConfig(delay_ms=0.5))  # inside the 2.8 ms feedback window
    rides_through(s)
    # Injections touch only enabled cycles: the first answer comes before the first command.
    assert inj["delayed"] == s["cycles"] - 1 and s["missed_feedback"] == 0
    assert s["bad_frames"] == {}
    s, inj, frames = run(FaultConfig(delay_ms=6.0))  # every answer after its cycle
    faulted_safely(s, frames, "FeedbackLost")
    assert s["missed_feedback"] == MAX_MISSED
    # Each late answer lands in the next cycle, a counter old; the last is still in flight.
    assert s["bad_frames"] == {"stale_counter": MAX_MISSED - 1}


def test_duplicates_are_stale_and_ignored() -> None:
    s, inj, _ = run(FaultConfig(duplicate_fraction=0.05))
    rides_through(s)
    assert inj["duplicated"] >= 20
    assert s["bad_frames"] == {"stale_counter": inj["duplicated"]}
    assert s["missed_feedback"] == 0


def test_reordered_feedback_is_a_miss_then_a_stale_frame() -> None:
    s, inj, _ = run(FaultConfig(reorder_fraction=0.02))
    rides_through(s)
    n = inj["reordered"]
    assert n >= 8
    # A held-back answer is a miss in its own cycle and stale in the next; the run may end
    # with one still held.
    assert n - 1 <= s["missed_feedback"] <= n
    assert s["bad_frames"] == {"stale_counter": s["missed_feedback"]}


def test_wrong_length_and_stale_frames_are_counted() -> None:
    s, inj, _ = run(FaultConfig(wrong_length_fraction=0.03, stale_fraction=0.03, seed=7))
    rides_through(s)
    assert inj["wrong_length"] >= 10 and inj["stale"] >= 10
    assert s["bad_frames"] == {"wrong_length": inj["wrong_length"],
                               "stale_counter": inj["stale"]}
    assert s["missed_feedback"] == 0


def test_encoder_spikes_and_velocity_extremes_are_implausible_and_held() -> None:
    s, inj, frames = run(FaultConfig(spike_fraction=0.01, velocity_extreme_fraction=0.01))
    rides_through(s)
    n = inj["spike"] + inj["velocity_extreme"]
    assert inj["spike"] >= 3 and inj["velocity_extreme"] >= 3
    assert n - 1 <= s["bad_frames"]["implausible"] <= n  # two in one frame count once
    # Held, not acted on: a 100000-count spike taken as real would saturate the current.
    assert max(abs(c["Current"]) for c in commands(frames)) < 30.0


def test_a_stuck_encoder_offset_trips_bad_feedback() -> None:
    s, _, frames = run(FaultConfig(spike_fraction=1.0), duration=2.0)
    faulted_safely(s, frames, "BadFeedback")
    assert s["bad_frames"]["implausible"] == MAX_MISSED


def test_a_short_silence_rides_through_a_long_one_faults() -> None:
    s, inj, _ = run(FaultConfig(silent_at_s=1.0, silent_for_s=0.010))  # 2-3 Syncs at 250 Hz
    rides_through(s)
    assert 2 <= inj["silent"] <= 3 and s["missed_feedback"] == inj["silent"]
    s, inj, frames = run(FaultConfig(silent_at_s=1.0, silent_for_s=0.5))
    faulted_safely(s, frames, "FeedbackLost")
    assert s["missed_feedback"] == MAX_MISSED == inj["silent"]


@pytest.mark.parametrize("kind,expected", [("EncoderError", "EncoderError"),
                                           ("OverCurrent", "DriveFault")])
def test_drive_fault_on_request(kind: str, expected: str) -> None:
    s, inj, frames = run(FaultConfig(fault_at_s=1.0, fault_kind=kind))
    assert inj == {f"fault_{kind}": 1}
    faulted_safely(s, frames, expected)
    t_fault = (s["cycles"] + s["skipped_slots"]) / RATE
    # The drive trips on its 1 ms tick; the next Sync's feedback carries it.
    assert 1.0 <= t_fault <= 1.0 + 2 / RATE


# -- bus-level faults -------------------------------------------------------------------------
class FlakyBus(simrig.SimBus):
    """A bus whose send fails like ENOBUFS every ``every``-th frame, and whose receive fails
    like a vanished interface after ``recv_ok`` calls."""

    def __init__(self, every: int = 0, recv_ok: int | None = None) -> None:
        super().__init__()
        self.every, self.recv_ok, self.sends, self.recvs = every, recv_ok, 0, 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sends += 1
        if self.every and self.sends % self.every == 0:
            raise can.CanOperationError("Failed to transmit: No buffer space available",
                                        error_code=105)
        super().send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.recvs += 1
        if self.recv_ok is not None and self.recvs > self.recv_ok:
            raise can.CanOperationError("Network is down", error_code=100)
        return super().recv(timeout)


def test_enobufs_is_counted_and_survived() -> None:
    bus = FlakyBus(every=97)
    d = Daemon(bus, daemon_config(RATE), clock=bus.clock, sleep=bus.sleep)
    rc = d.run(duration=2.0)
    bus.shutdown()
    s = d.summary()
    assert rc == 0 and s["faults"] == {}
    assert s["send_errors"] == bus.sends // 97 >= 10


def test_interface_gone_mid_run_is_a_bus_fault() -> None:
    bus = FlakyBus(recv_ok=300)
    d = Daemon(bus, daemon_config(RATE), clock=bus.clock, sleep=bus.sleep)
    rc = d.run(duration=5.0)
    bus.advance_to(bus.t + 0.01)
    bus.shutdown()
    s = d.summary()
    assert rc == 1 and s["faults"] == {"BusError": 1}
    cmds = commands(bus.frames("sarcd"))
    assert cmds[-1]["Enable"] == 0  # the send side still worked: the drive was disabled
    assert bus.node.state == 0


def test_injection_flags_are_checked_by_the_schema() -> None:
    from drive_emulator.cli import main, parse_inject
    from drive_emulator.faults import Injector

    assert parse_inject(["drop_fraction=0.1", "fault_at_s=2"]) == {"drop_fraction": 0.1,
                                                                    "fault_at_s": 2}
    assert not Injector(FaultConfig()).active and Injector(FaultConfig(delay_ms=1.0)).active
    assert main(["--iface", "x", "--inject", "drop_fraction=2"]) == 2  # out of range
    assert main(["--iface", "x", "--inject", "nosuch=1"]) == 2
    assert main(["--iface", "x", "--inject", "fault_kind=Melted"]) == 2
