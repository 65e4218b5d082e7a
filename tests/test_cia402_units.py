"""CiA 402 SI units (0x60A8, 0x60A9): the decoding, the emulated drive that reports in them, and
sarcd's link that reads them at bring-up and converts every sample from them."""

from __future__ import annotations

import math
import threading
import uuid

import can
import canopen
import pytest
from canopen import objectdictionary
from canopen.sdo import SdoAbortedError

from drive_emulator.cia402 import DEFAULT_EDS, Cia402Config, Cia402Drive
from sarcd.link.base import LinkError, Sample
from sarcd.link.cia402 import Cia402LinkConfig
from sarcd.link.cia402_units import UnitError, encode, position_unit, velocity_unit
from sarcd.schema import ConfigError, build
from tests.cia402_rig import ARM_S, SDO_S, cycles_until, samples_of

RPM = 2.0 * math.pi / 60.0
MILLI_RPM = 0xFDB44700  # 0.001 rpm: Synapticon's and maxon's finest velocity unit
TENTH_MILLIDEGREE = 0xFC410000  # 1e-4 degree


@pytest.mark.parametrize(("value", "scale", "text"), [
    (0x00B44700, RPM, "rev/min"),
    (0xFDB44700, 1e-3 * RPM, "0.001 rev/min"),
    (0xFFB44700, 0.1 * RPM, "0.1 rev/min"),
    (0x00B40300, 2.0 * math.pi, "rev/s"),
    (0x00100300, 1.0, "rad/s"),
    (0xFD100300, 1e-3, "0.001 rad/s"),
    (0x00410300, math.pi / 180.0, "deg/s"),
])
def test_velocity_units_decode_to_rad_per_s(value: int, scale: float, text: str) -> None:
    unit = velocity_unit(value)
    assert unit.scale == pytest.approx(scale, rel=1e-12) and unit.text == text


@pytest.mark.parametrize(("value", "scale"), [
    (0xFF410000, 0.1 * math.pi / 180.0),  # Nanotec's and Synapticon's 0.1 degree
    (0x00B40000, 2.0 * math.pi),
    (0xFC100000, 1e-4),
    (0x03410000, 1e3 * math.pi / 180.0),
])
def test_position_units_decode_to_rad(value: int, scale: float) -> None:
    assert position_unit(value).scale == pytest.approx(scale, rel=1e-12)


@pytest.mark.parametrize(("decode", "value", "says"), [
    (position_unit, 0x00C50000, "unit code 0xC5"),  # a vendor's increments: not guessed
    (position_unit, 0x00B44700, "no denominator"),
    (position_unit, 0x00B40001, "no denominator"),
    (velocity_unit, 0x00B44800, "time code 0x48"),
    (velocity_unit, 0x00B40000, "time code 0x00"),
    (velocity_unit, 0x00B44701, "bits 7..0"),
    (velocity_unit, 0x00014700, "unit code 0x01"),  # metres: a linear axis
    (velocity_unit, 0x04B44700, "power of ten 4"),
    (velocity_unit, 0xF6B44700, "power of ten -10"),
    (velocity_unit, 2**32, "not an UNSIGNED32"),
])
def test_other_units_are_refused_by_name(decode, value: int, says: str) -> None:
    with pytest.raises(UnitError, match=says):
        decode(value)


def test_the_refusals_say_what_would_be_taken() -> None:
    with pytest.raises(UnitError) as err:
        position_unit(0x00C50000)
    assert str(err.value) == ("0x00C50000: unit code 0xC5 is not rad (0x10), degree (0x41) or "
                              "revolution (0xB4)")
    with pytest.raises(UnitError) as err:
        velocity_unit(0x00B44800)
    assert str(err.value) == "0x00B44800: time code 0x48 is not second (0x03) or minute (0x47)"
    with pytest.raises(UnitError) as err:
        velocity_unit(0x04B44700)
    assert str(err.value) == "0x04B44700: power of ten 4 outside -9..3"
    # The ends of the UNSIGNED32 range are values to decode, refused for what they say.
    with pytest.raises(UnitError, match="unit code 0x00"):
        position_unit(0)
    with pytest.raises(UnitError, match=r"bits 7\.\.0"):
        velocity_unit(0xFFFFFFFF)
    with pytest.raises(UnitError, match="not an UNSIGNED32"):
        velocity_unit(-1)
    assert position_unit(0xFF410000).text == "0.1 deg" and str(position_unit(0x00100000)) == "rad"


def test_encode_is_the_inverse_of_the_fields() -> None:
    assert encode(-3, 0xB4, 0x47) == MILLI_RPM
    assert encode(-1, 0x41) == 0xFF410000
    assert velocity_unit(encode(2, 0x10, 0x03)).scale == pytest.approx(100.0)


def test_the_emulator_refuses_a_unit_it_cannot_report_in() -> None:
    with pytest.raises(ConfigError, match="velocity_unit: 0x00B40000: time code"):
        build(Cia402Config, {"velocity_unit": 0x00B40000}, "drive.yaml")
    with pytest.raises(ConfigError, match="position_unit: 0x00B44700"):
        build(Cia402Config, {"position_unit": 0x00B44700}, "drive.yaml")
    assert build(Cia402Config, {"velocity_unit": MILLI_RPM}, "x").velocity_unit == MILLI_RPM


def test_python_canopen_reads_the_units_from_the_emulated_drive() -> None:
    """A master that is not ours: python-canopen's SDO client against the emulator."""
    channel = f"cia402-units-{uuid.uuid4()}"
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = network.add_node(1, str(DEFAULT_EDS))
    node.sdo.RESPONSE_TIMEOUT = SDO_S
    drive = Cia402Drive(can.Bus(interface="virtual", channel=channel), 1,
                        Cia402Config(velocity_unit=MILLI_RPM))
    stop = threading.Event()
    thread = threading.Thread(target=drive.run, args=(stop.is_set,), daemon=True)
    thread.start()
    try:
        node.nmt.wait_for_heartbeat(2.0)
        assert int.from_bytes(node.sdo.upload(0x60A9, 0), "little") == MILLI_RPM
        with pytest.raises(SdoAbortedError) as err:  # not configured: not in the dictionary
            node.sdo.upload(0x60A8, 0)
        assert err.value.code == 0x06020000
    finally:
        stop.set()
        thread.join(5.0)
        network.disconnect()
        drive.bus.shutdown()


def moving(rig) -> list[dict[int, Sample]]:
    """Samples under a constant 4 A (twice the breakaway) once the motor has turned 1 rad."""
    return cycles_until(rig, lambda h: samples_of(h, 1) >= 100 and
                        rig.drives[0].plant.motor.q > 1.0, lambda n, t, s: 4.0,
                        patience=60.0, batch=20)


def velocity_over_travel(hist: list[dict[int, Sample]]) -> float:
    """Mean reported velocity over the travel per time of the last 60 samples: 1 when the
    velocity and the position are read in the same unit."""
    samples = [h[1] for h in hist if 1 in h][-60:]
    travel = samples[-1].q - samples[0].q
    mean_qdot = sum(s.qdot for s in samples) / len(samples)
    return mean_qdot * (samples[-1].t_rx - samples[0].t_rx) / travel


@pytest.mark.parametrize(("pos", "vel"), [(None, MILLI_RPM), (TENTH_MILLIDEGREE, None),
                                          (TENTH_MILLIDEGREE, 0xFD100300)])
def test_the_link_reads_the_units_and_the_samples_agree_with_the_plant(make_rig, pos, vel):
    rig = make_rig(drive_cfg=Cia402Config(sync_timeout_ms=500.0, position_unit=pos,
                                          velocity_unit=vel))
    rig.link.arm(ARM_S)
    node = rig.link.n[1]
    assert (node.position_unit is None) == (pos is None)
    assert (node.velocity_unit is None) == (vel is None)
    hist = moving(rig)
    assert velocity_over_travel(hist) == pytest.approx(1.0, abs=0.15)
    # Coasting at 0 A, friction stops the motor: then the sample and the plant must agree to
    # the encoder's count, however long this machine took between them.
    plant = rig.drives[0].plant
    hist = cycles_until(rig, lambda h: plant.motor.v == 0.0 and len(h) >= 20 and
                        all(1 in x and x[1].qdot == 0.0 for x in h[-10:]), patience=60.0,
                        batch=10)
    assert abs(hist[-1][1].q - plant.motor.q) < 2.0 * math.pi / 16384, (hist[-1][1], plant.motor.q)
    assert plant.motor.q > 1.0


def test_a_drive_in_milli_rpm_read_as_increments_is_off_by_its_factor(make_rig) -> None:
    """link.units: increments skips the objects; against a drive in 0.001 rpm that is the
    mistake the objects are read for (its velocity 9549/2607 = 3.66 times too large)."""
    rig = make_rig(Cia402LinkConfig(sdo_timeout=SDO_S, units="increments"),
                   Cia402Config(sync_timeout_ms=500.0, velocity_unit=MILLI_RPM))
    rig.link.arm(ARM_S)
    assert rig.link.n[1].velocity_unit is None
    factor = (1.0 / (1e-3 * RPM)) * (2.0 * math.pi / 16384)
    assert velocity_over_travel(moving(rig)) == pytest.approx(factor, rel=0.15)


def add_unit(drive: Cia402Drive, index: int, value: int) -> None:
    var = objectdictionary.ODVariable("SI unit", index, 0)
    var.data_type, var.access_type, var.default = objectdictionary.UNSIGNED32, "ro", value
    drive.od.add_object(var)


@pytest.mark.parametrize(("index", "value"), [(0x60A8, 0x00C50000), (0x60A9, 0x00B44800)])
def test_a_unit_the_link_cannot_convert_stops_the_bring_up(make_rig, index, value) -> None:
    rig = make_rig()
    add_unit(rig.drives[0], index, value)
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "BadParameter")
    assert f"0x{index:04X} SI unit 0x{value:08X}" in err.value.detail
    assert "link.units: increments" in err.value.detail
    assert not rig.drives[0].power.output_on


def test_units_increments_arms_a_drive_whose_unit_code_is_not_known(make_rig) -> None:
    rig = make_rig(Cia402LinkConfig(sdo_timeout=SDO_S, units="increments"))
    add_unit(rig.drives[0], 0x60A8, 0x00C50000)
    rig.link.arm(ARM_S)
    assert rig.drives[0].power.output_on and rig.link.n[1].position_unit is None


def test_an_sdo_abort_other_than_no_object_stops_the_bring_up(make_rig) -> None:
    rig = make_rig()
    add_unit(rig.drives[0], 0x60A9, MILLI_RPM)
    rig.drives[0].node.add_read_callback(
        lambda index, subindex, od: (_ for _ in ()).throw(SdoAbortedError(0x06010001))
        if index == 0x60A9 else None)
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.kind, err.value.node) == ("SdoAbort", 1)
    assert "0x60A9" in err.value.detail and "0x06010001" in err.value.detail


def add_pair(drive: Cia402Drive, index: int, first: int, second: int | None) -> None:
    """A factor-group record (0x6091 gear ratio, 0x6092 feed constant) in the drive's
    dictionary, as a drive that has one would (``second`` None: a record without sub 2)."""
    record = objectdictionary.ODRecord("factor", index)
    count = objectdictionary.ODVariable("count", index, 0)
    count.data_type, count.access_type, count.default = objectdictionary.UNSIGNED8, "ro", 2
    record.add_member(count)
    for sub, value in ((1, first), (2, second)):
        if value is None:
            continue
        var = objectdictionary.ODVariable(f"sub{sub}", index, sub)
        var.data_type, var.access_type, var.default = objectdictionary.UNSIGNED32, "rw", value
        record.add_member(var)
    drive.od.add_object(record)


@pytest.mark.parametrize(("gear", "feed", "position", "refused"), [
    ((1, 1), (16384, 1), None, None),  # increments: a feed of 16384 per revolution
    ((2, 2), (32768, 2), None, None),
    ((1, 1), (3600, 1), 0xFF410000, None),  # 0.1 degree: 3600 per revolution
    ((5, 1), None, None, "0x6091 gear ratio is 5:1; sarcd controls the motor shaft"),
    ((0, 0), None, None, "0x6091 gear ratio is 0:0"),
    (None, (1, 1), None, "0x6092 feed constant is 1 per 1 revolutions, but a revolution is "
                         "16384 position steps (increments)"),
    (None, (360, 1), 0xFF410000, "0x6092 feed constant is 360 per 1 revolutions, but a "
                                 "revolution is 3600 position steps (0.1 deg): set it so"),
])
def test_the_factor_group_must_leave_the_motor_shaft_as_it_is(make_rig, gear, feed, position,
                                                               refused):
    rig = make_rig(drive_cfg=Cia402Config(sync_timeout_ms=500.0, position_unit=position))
    if gear is not None:
        add_pair(rig.drives[0], 0x6091, *gear)
    if feed is not None:
        add_pair(rig.drives[0], 0x6092, *feed)
    if refused is None:
        rig.link.arm(ARM_S)
        assert rig.drives[0].power.output_on
        return
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "BadParameter")
    assert refused in err.value.detail, err.value.detail
    assert not rig.drives[0].power.output_on


def test_a_factor_group_record_without_its_second_sub_index_is_refused(make_rig) -> None:
    rig = make_rig()
    add_pair(rig.drives[0], 0x6091, 1, None)
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "BadParameter")
    assert err.value.detail == "0x6091 has sub-index 1 but not 2"


def test_an_sdo_timeout_on_an_optional_object_names_node_object_and_sub(make_rig) -> None:
    """A drive that does not answer for 0x60A8 (not an abort): a timeout, not "no object"."""
    rig = make_rig(Cia402LinkConfig(sdo_timeout=1.0))
    drive = rig.drives[0]
    serve_request = drive.node.sdo.on_request

    def deaf_to_60a8(can_id: int, data: bytearray, timestamp: float) -> None:
        if bytes(data[1:3]) != (0x60A8).to_bytes(2, "little"):
            serve_request(can_id, data, timestamp)

    drive.node.sdo.on_request = deaf_to_60a8
    with pytest.raises(LinkError) as err:
        rig.link.arm(ARM_S)
    assert (err.value.node, err.value.kind) == (1, "SdoTimeout")
    assert err.value.detail.startswith("read 0x60A8:0: ")
    assert not drive.power.output_on
