"""The emulated drive's fault injection, frame by frame (drive_emulator/node.py send_feedback).

Each injection at fraction 1.0 (every Sync), so nothing here is random: what a corrupted
feedback looks like on the bus, in which order the frames go out, and that nothing is injected
before the first enable or into a drive that is not enabled. The safety tests that rely on
these injections (tests/test_sim_safety.py, tests/test_faults.py) judge sarcd's answer; these
judge that the drive sends what they think it sends.
"""

from __future__ import annotations

import pytest

from drive_emulator.config import EmulatorConfig
from drive_emulator.faults import FaultConfig
from drive_emulator.node import DriveNode
from tests.harness import PROTO
from tests.test_drive_node import cmd, frame
from tests.test_drive_node_exact import Wire


def injected(**faults: object) -> tuple[DriveNode, Wire]:
    wire = Wire()
    node = DriveNode(wire, EmulatorConfig(faults=FaultConfig(**faults)))  # type: ignore[arg-type]
    return node, wire


def sync(node: DriveNode, counter: int, now: float) -> None:
    node.handle(frame("Sync", Counter=counter), now)


def feedback_bytes(wire: Wire) -> list[bytes]:
    out = [bytes(m.data) for m in wire.sent
           if PROTO.identify(m.arbitration_id)[0].name == "DriveFeedback"]
    wire.sent.clear()
    return out


def counters(wire: Wire) -> list[int]:
    return [int(f["Counter"]) for f in wire.frames("DriveFeedback")]


def enabled_at(node: DriveNode, wire: Wire, t: float) -> None:
    node.handle(cmd(0.0), t)
    wire.sent.clear()


@pytest.mark.parametrize("velocity,sent", [(3.0, 1), (-3.0, -1), (0.0, 1)])
def test_an_extreme_velocity_is_the_frame_limit_with_the_motion_s_sign(velocity: float,
                                                                      sent: int) -> None:
    node, wire = injected(velocity_extreme_fraction=1.0)
    enabled_at(node, wire, 0.0)
    node.plant.tracker.vel = velocity
    sync(node, 1, 0.0)
    (fb,) = wire.frames("DriveFeedback")
    assert fb["Velocity"] == sent * node._vmax and node._vmax > 100.0
    assert node.inject.injected["velocity_extreme"] == 1


def two_frames_for_one_sync(**faults: object) -> tuple[bytes, bytes, DriveNode]:
    node, wire = injected(**faults)
    enabled_at(node, wire, 0.0)
    sync(node, 7, 0.0)
    first, second = feedback_bytes(wire)
    return first, second, node


def test_a_wrong_length_frame_is_the_first_three_bytes_then_the_frame() -> None:
    short, full, node = two_frames_for_one_sync(wrong_length_fraction=1.0)
    assert len(full) == 8 and short == full[:3]
    assert node.inject.injected["wrong_length"] == 1


def test_a_stale_frame_is_the_previous_feedback_sent_again_first() -> None:
    node, wire = injected(stale_fraction=1.0)
    enabled_at(node, wire, 0.0)
    sync(node, 1, 0.0)
    assert counters(wire) == [1]  # nothing earlier to repeat
    assert node.inject.injected["stale"] == 0
    sync(node, 2, 0.001)
    sync(node, 3, 0.002)
    assert counters(wire) == [1, 2, 2, 3]
    assert node.inject.injected["stale"] == 2


def test_a_reordered_frame_goes_out_after_the_next_one() -> None:
    node, wire = injected(reorder_fraction=1.0)
    enabled_at(node, wire, 0.0)
    sync(node, 1, 0.0)
    assert counters(wire) == []  # held back
    sync(node, 2, 0.001)
    assert counters(wire) == [2, 1]
    sync(node, 3, 0.002)
    sync(node, 4, 0.003)
    assert counters(wire) == [4, 3]
    assert node.inject.injected["reordered"] == 4


def test_delayed_frames_go_out_at_their_time_in_the_order_they_were_made() -> None:
    node, wire = injected(delay_ms=5.0, stale_fraction=1.0)
    enabled_at(node, wire, 0.0)
    sync(node, 1, 0.0)
    sync(node, 2, 0.001)  # the stale copy of 1, then 2, both due at 6 ms
    node.flush_delayed(0.004)
    assert counters(wire) == []
    node.flush_delayed(0.005)
    assert counters(wire) == [1]
    node.flush_delayed(0.006)
    assert counters(wire) == [1, 2]
    assert node.pending == [] and node.inject.injected["delayed"] == 2


def test_nothing_is_injected_into_a_drive_that_is_not_enabled() -> None:
    node, wire = injected(wrong_length_fraction=1.0)
    sync(node, 1, 0.0)  # never enabled
    node.handle(cmd(0.0), 0.001)
    node.handle(cmd(0.0, enable=0), 0.002)  # enabled once, then disabled
    wire.sent.clear()
    sync(node, 2, 0.003)
    assert [len(b) for b in feedback_bytes(wire)] == [8]
    assert node.inject.injected["wrong_length"] == 0


def test_the_injection_clock_starts_at_the_first_enable() -> None:
    node, wire = injected(silent_at_s=0.5, silent_for_s=0.1)
    enabled_at(node, wire, 10.0)
    for k, t in enumerate((10.45, 10.52, 10.58, 10.62, 10.7)):
        node.handle(cmd(0.0), t)
        sync(node, k, t)
    assert counters(wire) == [0, 3, 4]
    assert node.inject.injected["silent"] == 2



def test_a_duplicated_frame_is_sent_twice_byte_for_byte() -> None:
    first, second, node = two_frames_for_one_sync(duplicate_fraction=1.0)
    assert first == second and len(first) == 8
    assert node.inject.injected["duplicated"] == 1


def test_delayed_frames_keep_their_order_when_it_is_not_their_bytes_order() -> None:
    """A reordered pair (2 before 1), both delayed to the same instant, goes out as made."""
    node, wire = injected(delay_ms=5.0, reorder_fraction=1.0)
    enabled_at(node, wire, 0.0)
    sync(node, 1, 0.0)
    sync(node, 2, 0.0)
    node.flush_delayed(0.005)
    assert counters(wire) == [2, 1]
