"""Fault injection: for each fault the drive emulator injects, what sarcd must do, with its
summary's counts checked against what was injected.

In one process over python-can's virtual bus at 250 Hz: a 4 ms period leaves room for the two
threads under one GIL, so the loop itself misses (almost) nothing and the counts are the
injection's. Ride through: rc 0, no fault, tracking still converged. Fault: rc 1, zero current
with Enable 0 as the last command, the drive left disabled.
"""

from __future__ import annotations

from dataclasses import replace

import can
import pytest

from drive_emulator.config import EmulatorConfig
from drive_emulator.faults import FaultConfig
from sarcd.daemon import Daemon
from tests.harness import Spy, daemon, daemon_config, drive, new_channel

RATE = 250.0
# 100 ms of misses before FeedbackLost: this VM stalls a thread for tens of ms now and then,
# and the tests that must fault inject longer than that.
MAX_MISSED = 25


def run(faults: FaultConfig, duration: float = 3.0, **cfg_kw) -> tuple[dict, dict, list]:
    ch = new_channel()
    spy = Spy(ch)
    with drive(ch, replace(EmulatorConfig(), faults=faults)) as node, \
            daemon(ch, daemon_config(RATE, max_missed_feedback=MAX_MISSED, **cfg_kw)) as d:
        rc = d.run(duration=duration)
    frames = spy.frames()
    spy.bus.shutdown()
    s = d.summary()
    s["rc"] = rc
    s["drive_state"] = node.state
    return s, dict(node.inject.injected), frames


def commands(frames: list) -> list[dict]:
    return [v for n, v in frames if n == "CurrentCommand"]


def matches(count: int, injected: int, natural: int = 0) -> bool:
    """A count in the summary accounts for the injections: one may still be in flight at the
    end, and a few misses and late (stale) frames are the threads' own scheduling; ``natural``
    adds those the run shows elsewhere (every answer that came too late is also stale)."""
    return injected - 1 <= count <= injected + 3 + natural


def rides_through(s: dict) -> None:
    assert s["rc"] == 0 and s["faults"] == {} and s["state"] == "Stopped"
    assert s["rms_error_last_1s"] < 2e-3


def faulted_safely(s: dict, frames: list, kind: str) -> None:
    assert s["rc"] == 1 and s["faults"] == {kind: 1} and s["state"] == "Fault"
    last = commands(frames)[-1]
    assert last["Enable"] == 0 and last["Current"] == 0.0
    assert s["drive_state"] == 0  # Enable 0 left the drive disabled, its fault cleared


def test_dropped_feedback_is_held_and_counted() -> None:
    s, inj, _ = run(FaultConfig(drop_fraction=0.02))
    rides_through(s)
    assert inj["dropped"] >= 8
    assert matches(s["missed_feedback"], inj["dropped"])


def test_small_delay_rides_through_large_delay_faults() -> None:
    s, inj, _ = run(FaultConfig(delay_ms=0.5))  # inside the 2.8 ms feedback window
    rides_through(s)
    assert inj["delayed"] >= 700 and s["missed_feedback"] <= 3
    assert s["latency_us"]["p50"] < 1000
    s, inj, frames = run(FaultConfig(delay_ms=6.0))  # every answer after its cycle
    faulted_safely(s, frames, "FeedbackLost")
    assert s["bad_frames"]["stale_counter"] >= MAX_MISSED - 1  # late answers, a cycle old


def test_duplicates_are_stale_and_ignored() -> None:
    s, inj, _ = run(FaultConfig(duplicate_fraction=0.05))
    rides_through(s)
    assert inj["duplicated"] >= 20
    assert matches(s["bad_frames"]["stale_counter"], inj["duplicated"], s["missed_feedback"])


def test_reordered_feedback_is_a_miss_then_a_stale_frame() -> None:
    s, inj, _ = run(FaultConfig(reorder_fraction=0.02))
    rides_through(s)
    n = inj["reordered"]
    assert n >= 8
    assert matches(s["missed_feedback"], n)
    assert matches(s["bad_frames"]["stale_counter"], n, s["missed_feedback"] - n)


def test_wrong_length_and_stale_frames_are_counted() -> None:
    s, inj, _ = run(FaultConfig(wrong_length_fraction=0.03, stale_fraction=0.03, seed=7))
    rides_through(s)
    assert inj["wrong_length"] >= 10 and inj["stale"] >= 10
    assert s["bad_frames"]["wrong_length"] == inj["wrong_length"]
    assert matches(s["bad_frames"]["stale_counter"], inj["stale"], s["missed_feedback"])
    assert s["missed_feedback"] <= 3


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
    # 10 ms is 2-3 Syncs at 250 Hz; fewer land in it when the drive's thread runs late.
    s, inj, _ = run(FaultConfig(silent_at_s=1.0, silent_for_s=0.010))
    rides_through(s)
    assert 1 <= inj["silent"] <= 3 and matches(s["missed_feedback"], inj["silent"])
    s, inj, frames = run(FaultConfig(silent_at_s=1.0, silent_for_s=0.5))
    faulted_safely(s, frames, "FeedbackLost")
    assert MAX_MISSED <= s["missed_feedback"] <= MAX_MISSED + 3
    assert inj["silent"] >= MAX_MISSED


@pytest.mark.parametrize("kind,expected", [("EncoderError", "EncoderError"),
                                           ("OverCurrent", "DriveFault")])
def test_drive_fault_on_request(kind: str, expected: str) -> None:
    s, inj, frames = run(FaultConfig(fault_at_s=1.0, fault_kind=kind))
    assert inj == {f"fault_{kind}": 1}
    faulted_safely(s, frames, expected)
    t_fault = (s["cycles"] + s["skipped_slots"]) / RATE
    assert 0.95 < t_fault < 1.2  # within a few cycles of the drive's fault


# -- bus-level faults -------------------------------------------------------------------------
class FlakyBus(can.BusABC):
    """A virtual bus whose send fails like ENOBUFS every ``every``-th frame, and whose receive
    fails like a vanished interface after ``recv_ok`` calls."""

    def __init__(self, channel: str, every: int = 0, recv_ok: int | None = None) -> None:
        self.inner = can.Bus(interface="virtual", channel=channel)
        self.every, self.recv_ok, self.sends, self.recvs = every, recv_ok, 0, 0
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sends += 1
        if self.every and self.sends % self.every == 0:
            raise can.CanOperationError("Failed to transmit: No buffer space available",
                                        error_code=105)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self.recvs += 1
        if self.recv_ok is not None and self.recvs > self.recv_ok:
            raise can.CanOperationError("Network is down", error_code=100)
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()
        self.inner.shutdown()


def test_enobufs_is_counted_and_survived() -> None:
    ch = new_channel()
    bus = FlakyBus(ch, every=97)
    with drive(ch):
        d = Daemon(bus, daemon_config(RATE))
        rc = d.run(duration=2.0)
    bus.shutdown()
    s = d.summary()
    assert rc == 0 and s["faults"] == {}
    assert s["send_errors"] == bus.sends // 97 >= 10


def test_interface_gone_mid_run_is_a_bus_fault() -> None:
    ch = new_channel()
    bus = FlakyBus(ch, recv_ok=300)
    spy = Spy(ch)
    with drive(ch) as node:
        d = Daemon(bus, daemon_config(RATE))
        rc = d.run(duration=5.0)
    bus.shutdown()
    s = d.summary()
    assert rc == 1 and s["faults"] == {"BusError": 1}
    cmds = [v for n, v in spy.frames() if n == "CurrentCommand"]
    assert cmds[-1]["Enable"] == 0  # the send side still worked: the drive was disabled
    assert node.state == 0
    spy.bus.shutdown()


def test_injection_flags_are_checked_by_the_schema() -> None:
    from drive_emulator.cli import main, parse_inject
    from drive_emulator.faults import Injector

    assert parse_inject(["drop_fraction=0.1", "fault_at_s=2"]) == {"drop_fraction": 0.1,
                                                                    "fault_at_s": 2}
    assert not Injector(FaultConfig()).active and Injector(FaultConfig(delay_ms=1.0)).active
    assert main(["--iface", "x", "--inject", "drop_fraction=2"]) == 2  # out of range
    assert main(["--iface", "x", "--inject", "nosuch=1"]) == 2
    assert main(["--iface", "x", "--inject", "fault_kind=Melted"]) == 2
