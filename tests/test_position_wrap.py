"""A drive's INT32 position rolls over (at 2^24 counts/rev after 128 revolutions; an absolute
multi-turn encoder can power up anywhere in its range): sarcd must track across it as if it
were not there, in the native and the CiA 402 profile, and sarcdump's rebuilt record too.
Without the extension the step reads as 2^32 counts, the axis refuses the samples as
implausible and trips BadFeedback: safe, but no way to run such an axis."""

from __future__ import annotations

import math
from dataclasses import replace
from itertools import pairwise

import can
import pytest

from drive_emulator.cia402 import Cia402Config
from drive_emulator.config import DriveParams, EmulatorConfig
from drive_emulator.faults import FaultConfig
from sarcd.control import trajectory
from sarcd.frames.native import Protocol
from sarcd.inspect import logrecord
from sarcd.inspect.decode import decode
from sarcd.results.metrics import summary as record_summary
from tests import simrig
from tests.cia402_rig import ARM_S, cycles_until
from tests.harness import daemon_config

RES = 2 * math.pi / 16384
# The paper's reference, 0.2 cos(5t) - 0.2, crosses -0.2 rad every 0.63 s; the drive's
# Position rolls over right there: 2^31 at floor(-0.2 / RES) = -522 counts.
OFFSET = 2**31 + 522
SECONDS = 3.0


@pytest.fixture(scope="module")
def runs() -> tuple[simrig.Run, simrig.Run]:
    base_cfg = daemon_config(1000.0)
    base = simrig.run(base_cfg, duration=SECONDS)
    # sarcd takes the first reading as it is (-2^31 + 522 counts) and the reference there.
    shift = (OFFSET - 2**32) * RES
    cfg = replace(base_cfg, trajectory=trajectory.parse(
        {"kind": "cosine", "amplitude": 0.2, "omega": 5.0, "offset": -0.2 + shift}))
    emu = EmulatorConfig()
    wrapped = simrig.run(cfg, duration=SECONDS,
                         emulator=replace(emu, drive=DriveParams(position_offset=OFFSET)))
    return base, wrapped


def test_the_native_axis_tracks_across_the_roll_over_as_without_it(runs) -> None:
    base, wrapped = runs
    s = wrapped.summary
    assert wrapped.rc == 0 and s["faults"] == {} and s["bad_frames"] == {}
    assert s["missed_feedback"] == 0
    positions = [f.values["Position"] for f in wrapped.frames if f.name == "DriveFeedback"]
    # On the wire: both ends of the register, back and forth.
    assert max(positions) > 2**31 - 1100 and min(positions) < -2**31 + 600
    flips = sum((a > 0) != (b > 0) for a, b in pairwise(positions))
    assert flips >= 4
    # Measured: 8.8856e-4 rad both, equal to 7 digits: float64 at 8e5 rad rounds to 1e-10 rad.
    assert s["rms_error_half"] == pytest.approx(base.summary["rms_error_half"], rel=1e-3)
    assert s["max_error_half"] == pytest.approx(base.summary["max_error_half"], rel=1e-3)
    assert s["final_estimates"]["J_hat"] == pytest.approx(
        base.summary["final_estimates"]["J_hat"], rel=1e-4)


def test_sarcdump_rebuilds_the_record_across_the_roll_over(runs) -> None:
    _, wrapped = runs
    cfg = wrapped.daemon.cfg
    proto = Protocol()
    cols = logrecord.from_frames((decode(proto, m) for _t, _who, m in wrapped.bus.log), 1,
                                 cfg.counts_per_rev, 1e-3, cfg.trajectory)
    rebuilt = record_summary(cols, 1e-3)
    assert rebuilt["rms_error_half"] == pytest.approx(wrapped.summary["rms_error_half"],
                                                      rel=0.05)
    assert float(cols["q"].max() - cols["q"].min()) < 0.5  # the 0.4 rad stroke, not 2^32 counts


@pytest.mark.parametrize(("unit", "offset", "scale"), [
    (None, 2**31 - 300, RES),  # increments: rolls over after 0.12 rad
    (0xFC410000, 2**31 - 100_000, math.radians(1e-4)),  # 1e-4 degree: after 0.17 rad
])
def test_the_cia402_axis_reads_across_the_roll_over(make_rig, unit, offset, scale) -> None:
    rig = make_rig(drive_cfg=Cia402Config(sync_timeout_ms=500.0, position_unit=unit,
                                          position_offset=offset))
    rig.link.arm(ARM_S)
    plant = rig.drives[0].plant
    # 4 A (twice the breakaway) until the motor has turned 1 rad, then coast to a stop.
    cycles_until(rig, lambda h: plant.motor.q > 1.0, lambda n, t, s: 4.0, patience=60.0,
                 batch=20)
    hist = cycles_until(rig, lambda h: plant.motor.v == 0.0 and len(h) >= 20 and
                        all(1 in x and x[1].qdot == 0.0 for x in h[-10:]), patience=60.0,
                        batch=10)
    assert rig.link.n[1].tpdo1[1] < 0  # the drive's 0x6064 did roll over
    # The sample is the drive's zero plus the motor's travel, to the encoder's count.
    q = hist[-1][1].q - offset * scale
    assert abs(q - plant.motor.q) < 1.5 * RES, (q, plant.motor.q)


def test_sarcdump_extends_every_feedback_as_the_link_does_not_only_the_answered_ones() -> None:
    """The drive's first feedback (the daemon's first reading, before its first command)
    sits just below the roll-over; the first one a command answers, just past it. Rebuilt
    from the answered ones only, the record would start a whole span (2^32 counts) off the
    daemon's."""
    proto = Protocol()
    frames = []
    for c, pos in ((1, 2**31 - 3), (2, -2**31 + 2), (3, -2**31 + 5)):
        for name, values in (("DriveFeedback", {"Position": pos, "Velocity": 0.0, "Counter": c,
                                                "Enabled": 1, "Fault": 0, "EncoderError": 0}),
                             ("CurrentCommand", {"Current": 0.1, "Counter": c,
                                                 "Enable": int(c > 1)})):
            fid, data = proto.encode(name, values)
            frames.append(decode(proto, can.Message(arbitration_id=fid, data=data,
                                                    is_extended_id=False)))
    cols = logrecord.from_frames(frames, 1, 16384, 1e-3, trajectory.PAPER)
    assert [round(q / RES - 0.5) for q in cols["q"]] == [2**31 + 2, 2**31 + 5]


def test_a_top_bit_glitch_is_one_refused_sample_not_a_trip() -> None:
    """Position 2^31 counts off (the register's top bit flipped) in a few feedbacks: each is
    refused as implausible and held, and the run goes on, as with any spike. Had the
    extension taken the glitch as its reference, every later sample would read a span off
    and the axis would trip BadFeedback."""
    r = simrig.run(daemon_config(1000.0), duration=SECONDS,
                   faults=FaultConfig(spike_fraction=0.002, spike_counts=2**31))
    spikes = r.drive.inject.injected["spike"]
    assert r.rc == 0 and r.summary["faults"] == {} and spikes >= 2
    assert r.summary["bad_frames"] == {"implausible": spikes}
