"""sarcdump: candump format, DBC decoding, logs, statistics and plots."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from sarcd.cli import dump
from sarcd.frames.native import Protocol
from sarcd.inspect.busstats import TrafficStats, frame_bits, stuff_bits
from sarcd.inspect.candump import LogFormatError, format_line, parse_line, read_log
from sarcd.inspect.decode import decode
from tests import simrig
from tests.harness import daemon, daemon_config, drive, new_channel

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures"
PROTO = Protocol()


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A 2 s closed-loop session at 500 Hz on the simulated timeline (tests/simrig.py), every
    frame written as a candump -L log: the same log on any machine, however busy."""
    r = simrig.run(daemon_config(500.0), duration=2.0)
    path = tmp_path_factory.mktemp("session") / "session.log"
    path.write_text("".join(format_line(m, "vcan0") + "\n" for _t, _who, m in r.bus.log))
    return path, {**r.summary, "drive_heartbeats": r.drive.heartbeat}


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sarcd.cli.dump", *args], capture_output=True,
                          text=True, timeout=60, cwd=ROOT)


SAMPLES = {
    "Sync": {"Counter": 7},
    "CurrentCommand": {"Current": -1.25, "Counter": 200, "Enable": 1},
    "DriveFeedback": {"Position": -123456, "Velocity": 0.512, "Counter": 9, "Enabled": 1,
                      "Fault": 0, "EncoderError": 0},
    "DriveStatus": {"State": 2, "FaultCode": 1, "MeasuredCurrent": 0.5,
                    "TimeSinceCommand": 51.2, "Heartbeat": 3},
    "ControllerStatus": {"State": 2, "FaultCode": 0, "Overruns": 12, "J_hat": 1.997,
                         "tau_st_hat": 1.486},
}


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_dbc_message_decodes_with_units_and_labels(name: str) -> None:
    fid, data = PROTO.encode(name, SAMPLES[name])
    d = decode(PROTO, can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    assert d.error is None and d.name == name and d.node == (0 if name == "Sync" else 1)
    for k, v in SAMPLES[name].items():
        assert d.values[k] == pytest.approx(v, abs=1e-9)
    sig = PROTO.db.get_message_by_name(name)
    assert d.units == {s.name: s.unit or "" for s in sig.signals}
    if name == "DriveStatus":
        assert d.labels == {"State": "Fault", "FaultCode": "CommandTimeout"}
        assert "State=2 (Fault)" in d.text() and "TimeSinceCommand=51.2 ms" in d.text()


def test_unknown_and_misshapen_frames_are_shown_with_the_reason() -> None:
    unk = decode(PROTO, can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False))
    assert unk.error == "unknown_id" and "0x555" in unk.text()
    short = decode(PROTO, can.Message(arbitration_id=0x121, data=b"\x01\x02\x03",
                                      is_extended_id=False))
    assert short.error == "wrong_length" and short.name == "DriveFeedback"
    assert "3 bytes" in short.text()
    bad = decode(PROTO, can.Message(arbitration_id=0x701, data=b"\xff" * 8,
                                    is_extended_id=False))
    assert bad.error == "out_of_range"


def test_candump_format_matches_can_utils_byte_for_byte() -> None:
    # Lines written by can-utils' candump -L over vcan0 in the CI guest (tests/vcan/).
    lines = [ln for ln in (FIXTURES / "candump-vcan.log").read_text().splitlines() if ln]
    assert len(lines) >= 20
    for ln in lines:
        assert format_line(parse_line(ln)) == ln


def test_candump_format_details() -> None:
    m = can.Message(timestamp=12.5, arbitration_id=0x1F, data=b"\xde\xad", is_extended_id=False)
    assert format_line(m, "can1") == "(0000000012.500000) can1 01F#DEAD"
    ext = can.Message(timestamp=1.0, arbitration_id=0x1ABCDE, data=b"", is_extended_id=True)
    assert format_line(ext, "vcan0") == "(0000000001.000000) vcan0 001ABCDE#"
    rtr = can.Message(timestamp=1.0, arbitration_id=0x123, is_remote_frame=True, dlc=4,
                      is_extended_id=False)
    assert format_line(rtr, "vcan0") == "(0000000001.000000) vcan0 123#R4"
    assert parse_line(format_line(rtr, "vcan0")).dlc == 4


@pytest.mark.parametrize("line,reason", [
    ("(1.0) vcan0 121", "no '#'"),
    ("(1.0) vcan0 12#00", "3 or 8 hex"),
    ("(1.0) vcan0 121#0", "even number"),
    ("(x) vcan0 121#00", "not a number"),
    ("1.0 vcan0 121#00", "parentheses"),
    ("(1.0) vcan0", "expected"),
    ("(1.0) vcan0 121#" + "00" * 9, "too many"),
])
def test_corrupt_lines_are_rejected_with_the_reason(line: str, reason: str) -> None:
    with pytest.raises(LogFormatError, match=reason):
        parse_line(line, 4, "x.log")


def test_corrupt_or_truncated_log_names_the_line(session, tmp_path: Path) -> None:
    path, _ = session
    lines = path.read_text().splitlines()
    broken = tmp_path / "broken.log"
    broken.write_text("\n".join(lines[:5]) + "\n" + lines[5][:-3] + "\n")  # cut mid-frame
    p = run(str(broken), "--quiet")
    assert p.returncode == 1
    assert f"{broken}:6:" in p.stderr


def test_session_log_round_trips_through_log_and_python_can(session, tmp_path: Path) -> None:
    path, _ = session
    out = tmp_path / "again.log"
    p = run(str(path), "--quiet", "--log", str(out))
    assert p.returncode == 0, p.stderr
    assert out.read_text() == path.read_text()
    ours = list(read_log(path))
    theirs = list(can.LogReader(str(out)))  # python-can's candump reader
    assert len(theirs) == len(ours) > 1000
    for a, b in zip(ours, theirs, strict=True):
        assert (a.arbitration_id, bytes(a.data)) == (b.arbitration_id, bytes(b.data))
        assert a.timestamp == pytest.approx(b.timestamp, abs=1e-6)


def test_cantools_decode_accepts_the_log(session) -> None:
    path, _ = session
    head = "".join(path.read_text().splitlines(keepends=True)[:50])
    p = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                        str(ROOT / "dbc" / "sarcd.dbc")], input=head, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "Sync(Counter: " in p.stdout and "DriveFeedback(" in p.stdout


def test_filter_and_json(session) -> None:
    path, summary = session
    p = run(str(path), "--filter", "DriveFeedback", "--json")
    assert p.returncode == 0, p.stderr
    objs = [json.loads(ln) for ln in p.stdout.splitlines()]
    assert {o["message"] for o in objs} == {"DriveFeedback"}
    assert len(objs) >= summary["cycles"] - summary["missed_feedback"]
    first = objs[0]
    assert first["id"] == 0x121 and first["signals"]["Position"]["unit"] == "counts"
    assert first["candump"].startswith("(") and " vcan0 121#" in first["candump"]
    assert run(str(path), "--filter", "NoSuchMessage").returncode == 2
    by_node = run(str(path), "--filter", "node=2", "--quiet", "--stats", "--json")
    assert json.loads(by_node.stdout)["stats"]["frames"] == 0


def test_stats_count_rates_and_bus_load(session) -> None:
    path, summary = session
    p = run(str(path), "--quiet", "--stats", "--json", "--bitrate", "500000")
    assert p.returncode == 0, p.stderr
    st = json.loads(p.stdout)["stats"]
    sync = st["messages"]["Sync[0]"]
    # Every cycle sends one Sync; WaitFeedback and skipped slots account for the rest.
    assert sync["count"] >= summary["cycles"]
    # The rate the loop ran at: 500 Hz less the slots it skipped after overruns (a busy
    # machine skips some; the tool must see exactly that, not the nominal rate).
    ran = sync["count"] / (sync["count"] + summary["skipped_slots"])
    assert sync["rate_hz"] == pytest.approx(500 * ran, rel=0.02)
    assert sync["period_ms_p50"] == pytest.approx(2.0, rel=0.05)  # absolute deadlines
    hb = st["messages"]["DriveStatus[1]"]
    assert hb["count"] == summary["drive_heartbeats"]  # every heartbeat the drive sent
    assert hb["rate_hz"] <= 10 * 1.02  # late ticks only ever slow it
    # Sync (1 byte) + feedback (8) + command (4) at 500 Hz: about 47-50% of the bits below,
    # so 20-30% of 500 kbit/s with stuffing, scaled by the share of slots that ran.
    assert 20.0 * ran < st["bus_load_pct"] < 30.0 * ran
    # Counter gaps: a Sync is missing exactly where an overrun skipped a slot; a feedback
    # also where it was missed.
    assert sync["counter_lost"] == summary["skipped_slots"]
    assert st["messages"]["DriveFeedback[1]"]["counter_lost"] <= \
        summary["missed_feedback"] + summary["skipped_slots"]
    text = run(str(path), "--quiet", "--stats").stdout
    assert "Sync[0]" in text and "bus load" in text


def test_frame_bits_include_stuffing() -> None:
    assert stuff_bits([0] * 5) == 1
    assert stuff_bits([0] * 9) == 1
    assert stuff_bits([0] * 10) == 2
    assert stuff_bits([0, 0, 0, 0, 0, 1, 1, 1, 1]) == 2  # the stuff bit starts the next run
    assert stuff_bits([0, 1] * 20) == 0
    for n in range(9):
        m = can.Message(arbitration_id=0x000, data=b"\x00" * n, is_extended_id=False)
        base = 47 + 8 * n
        assert base < frame_bits(m) <= base + (34 + 8 * n - 1) // 4
    alt = can.Message(arbitration_id=0x555, data=b"\x55" * 8, is_extended_id=False)
    assert frame_bits(alt) < frame_bits(can.Message(arbitration_id=0, data=b"\0" * 8,
                                                    is_extended_id=False))


def test_stats_counter_gaps() -> None:
    st = TrafficStats(1_000_000)
    for k, c in enumerate([1, 2, 3, 6, 7, 7, 8]):
        fid, data = PROTO.encode("Sync", {"Counter": c})
        st.add(decode(PROTO, can.Message(timestamp=k * 1e-3, arbitration_id=fid, data=data,
                                         is_extended_id=False)))
    m = st.report()["messages"]["Sync[0]"]
    assert m["counter_gaps"] == 2 and m["counter_lost"] == 2


def test_plot_from_a_session_log_and_from_a_record(session, tmp_path: Path) -> None:
    path, summary = session
    p = run(str(path), "--quiet", "--plot", str(tmp_path / "figs"), "--config",
            str(ROOT / "tests" / "fixtures" / "sarcd-500hz.yaml"))
    assert p.returncode == 0, p.stderr
    pngs = sorted(f.name for f in (tmp_path / "figs").glob("*.png"))
    assert {"fig04_position.png", "fig09_adaptation.png", "tracking_error_log.png"} <= set(pngs)
    # The record rebuilt from the frames has the error the daemon measured.
    from sarcd.daemon import DaemonConfig
    from sarcd.inspect import logrecord
    from sarcd.results.metrics import summary as record_summary

    cfg = DaemonConfig()
    cols = logrecord.from_frames((decode(PROTO, m) for m in read_log(path)), 1,
                                 cfg.counts_per_rev, 1 / 500, cfg.trajectory)
    rebuilt = record_summary(cols, 1 / 500)
    assert rebuilt["rms_error_last_1s"] == pytest.approx(summary["rms_error_last_1s"], rel=0.05)
    assert run(str(tmp_path / "none.log"), "--quiet").returncode == 2  # a log name: no such file


def test_dump_help_and_version() -> None:
    assert "candump" in run("--help").stdout
    assert run("--version").stdout.startswith("sarcdump ")
    assert dump.parser().parse_args(["vcan0"]).interface == "socketcan"


def test_live_capture_with_stats(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    import threading

    ch = new_channel()
    with drive(ch), daemon(ch) as d:
        th = threading.Thread(target=d.run, kwargs={"duration": 1.5}, daemon=True)
        th.start()
        rc = dump.main(["--interface", "virtual", ch, "--duration", "1.0", "--log",
                        str(tmp_path / "live.log"), "--stats", "--filter", "Sync",
                        "--filter", "DriveFeedback"])
        th.join(timeout=10)
    assert rc == 0
    out = capsys.readouterr().out.splitlines()
    frames = [ln for ln in out if ln.startswith("(")]
    syncs = sum(" Sync node 0: " in ln for ln in frames)
    # The drive answers every Sync: the two counts differ only at the window's edges.
    assert syncs > 0 and abs(syncs - sum(" DriveFeedback node 1: " in ln for ln in frames)) <= 2
    assert all(" Sync node 0: Counter=" in ln or " DriveFeedback node 1: " in ln
               for ln in frames)
    assert any(ln.startswith("Sync[0]") for ln in out)  # the --stats table at the end
    logged = (tmp_path / "live.log").read_text().splitlines()
    assert [ln.split("  ")[0] for ln in frames] == logged


@pytest.mark.parametrize("ext", ["asc", "blf", "csv", "trc"])
def test_python_can_log_formats_decode_the_same(session, tmp_path: Path, ext: str) -> None:
    path, _ = session
    frames = list(read_log(path))[:300]
    other = tmp_path / f"session.{ext}"
    with can.Logger(str(other)) as writer:
        for m in frames:
            writer.on_message_received(m)
    p = run(str(other), "--json")
    assert p.returncode == 0, p.stderr
    objs = [json.loads(ln) for ln in p.stdout.splitlines()]
    assert [(o["id"], o["data"]) for o in objs] == \
        [(m.arbitration_id, bytes(m.data).hex().upper()) for m in frames]
    assert {o["message"] for o in objs} >= {"Sync", "DriveFeedback", "CurrentCommand"}


TWO_AXES_YAML = """\
loop: {rate_hz: 250, status_rate_hz: 1, max_missed_feedback: 100}
axes:
  - {node_id: 1}
  - {node_id: 2, trajectory: {kind: sine, amplitude: 0.3, omega: 2.0}}
"""


@pytest.fixture(scope="module")
def two_axis_session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """3 s of two axes at 250 Hz (node 2 on its own sine), every frame in a candump -L log,
    and each axis's record as the daemon kept it. Threads on the virtual bus: 100 missed
    cycles and the drives' 250 ms watchdog ride through this VM's stalls."""
    from sarcd import config
    from sarcd.daemon import DaemonConfig
    from tests.harness import TOLERANT_DRIVE, drives

    d = tmp_path_factory.mktemp("two-axes")
    yaml = d / "sarcd.yaml"
    yaml.write_text(TWO_AXES_YAML)
    cfg = config.load(DaemonConfig, yaml)
    emu = TOLERANT_DRIVE
    ch = new_channel()
    tap = can.Bus(interface="virtual", channel=ch)
    with drives(ch, [replace(emu, bus=replace(emu.bus, node_id=n)) for n in (1, 2)]), \
            daemon(ch, cfg) as sarcd:
        sarcd.run(duration=3.0)
    frames = []
    while (m := tap.recv(timeout=0)) is not None:
        frames.append(m)
    tap.shutdown()
    log = d / "two-axes.log"
    log.write_text("".join(format_line(m, "vcan0") + "\n" for m in frames))
    return log, yaml, {a.node: a.recorder.columns() for a in sarcd.axes}


def test_plot_of_a_two_axis_log_has_a_row_per_node(two_axis_session, tmp_path: Path) -> None:
    from sarcd import config
    from sarcd.daemon import DaemonConfig
    from sarcd.results import plots

    log, yaml, kept = two_axis_session
    cfg = config.load(DaemonConfig, yaml)
    recs = dump.records([decode(PROTO, m) for m in read_log(log)], cfg)
    assert sorted(recs) == [1, 2]
    for node, cols in recs.items():
        # Each rebuilt with its own axis's reference: the error of every cycle the daemon
        # recorded is the one it measured (node 2 against node 1's reference would be off by
        # the whole sine). The rebuild also has the cycles whose feedback came after the
        # daemon's deadline: it held the command, the frames still pair up.
        own = dict(zip(np.round(kept[node]["t"], 9), kept[node]["e"], strict=True))
        at = {t: e for t, e in zip(np.round(cols["t"], 9), cols["e"], strict=True) if t in own}
        assert len(at) == len(own) > 100, node
        assert max(abs(e - own[t]) for t, e in at.items()) < 1e-9, node
    fig = plots.axes_figure(recs, {1: "SARC", 2: "SARC"})
    grid = fig.axes
    assert len(grid) == 2 * 3
    assert [ax.get_title() for ax in grid[::3]] == ["node 1: SARC position",
                                                   "node 2: SARC position"]
    for row, node in zip((grid[0:3], grid[3:6]), (1, 2), strict=True):
        qd_line, q_line = row[0].get_lines()
        assert list(qd_line.get_ydata()) == list(recs[node]["qd"])
        assert list(q_line.get_ydata()) == list(recs[node]["q"])
        assert list(row[2].get_lines()[0].get_ydata()) == list(recs[node]["i"])

    p = run(str(log), "--quiet", "--plot", str(tmp_path / "all"), "--config", str(yaml))
    assert p.returncode == 0, p.stderr
    out = tmp_path / "all"
    assert (out / "axes.png").is_file()
    for node in (1, 2):
        assert (out / f"node{node}" / "fig04_position.png").is_file()
    p = run(str(log), "--quiet", "--plot", str(tmp_path / "one"), "--config", str(yaml),
            "--filter", "node=2")
    assert p.returncode == 0, p.stderr
    one = tmp_path / "one"
    assert (one / "fig04_position.png").is_file() and not (one / "axes.png").exists()
