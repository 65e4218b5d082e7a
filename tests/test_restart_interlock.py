"""The restart interlock (``--restart-interlock FILE``): a run that trips, crashes or is killed
leaves FILE, and the next start refuses to touch the drives until ``--clear-interlock``; an
orderly end removes it. sarcd runs in this process on python-can's virtual bus, the emulator in
a thread, as in test_cli_signals."""

from __future__ import annotations

import configparser
import json
import os
import signal
import socket
import time
from dataclasses import replace
from datetime import datetime
from pathlib import Path

import pytest

from drive_emulator.config import DriveParams, EmulatorConfig
from drive_emulator.faults import FaultConfig
from sarcd.cli import daemon as cli
from sarcd.daemon import interlock as interlock_module
from sarcd.daemon.core import Daemon
from sarcd.daemon.interlock import InterlockEngagedError, RestartInterlock, boot_id, describe
from tests.busrig import TimedSpy, commands, from_last_sync, off
from tests.harness import drive, new_channel
from tests.test_cli_signals import CONFIG, signal_once_running

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _signals_restored():
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


# What the emulated drive sends unasked; everything else on the bus is sarcd's or an answer to it.
DRIVE_OWN = ("DriveStatus",)


def run(tmp_path: Path, latch: Path, faults: FaultConfig | None = None,
        signum: int | None = None, duration: float = 60.0) -> tuple[int, list]:
    """sarcd's run and the frames on the bus but the drive's own status."""
    cfg = tmp_path / "sarcd.yaml"
    cfg.write_text(CONFIG)
    ch = new_channel()
    spy = TimedSpy(ch)
    with drive(ch, replace(EmulatorConfig(), drive=DriveParams(watchdog_ms=1000.0),
                           faults=faults or FaultConfig())), signal_once_running(signum):
        rc = cli.main(["--interface", "virtual", "--iface", ch, "--config", str(cfg),
                       "--duration", str(duration), "--restart-interlock", str(latch)])
    frames = [f for f in spy.frames() if f.name not in DRIVE_OWN]
    spy.close()
    return rc, frames


def test_a_trip_keeps_the_interlock_and_the_next_start_touches_no_drive(tmp_path, capsys):
    latch = tmp_path / "interlock.json"
    rc, frames = run(tmp_path, latch, FaultConfig(fault_at_s=0.5, fault_kind="OverCurrent"))
    assert rc == 1 and all(off(c) for c in from_last_sync(frames))
    record = json.loads(latch.read_text())
    assert record["state"] == "fault" and record["fault"] == "DriveFault"
    # The drive's trip reaches sarcd by whichever frame it reads first: the next feedback's
    # fault bit, or the periodic DriveStatus (code 2, OverCurrent) when that goes out between
    # the trip and the next Sync (one run in the full suite, 2026-12-25).
    assert record["node"] == 1 and record["detail"] in (
        "feedback carries the drive's fault bit", "drive reports fault code 2")
    assert record["pid"] == os.getpid() and record["channel"].startswith("sarcd-test")
    assert record["host"] == socket.gethostname()
    assert abs(datetime.strptime(record["time"], "%Y-%m-%dT%H:%M:%S%z").timestamp()
               - time.time()) < 600
    # Written through a temporary file renamed over it; the lock file beside it.
    assert sorted(f.name for f in tmp_path.iterdir() if f.name.startswith("interlock")) == \
        ["interlock.json", "interlock.json.lock"]
    said = capsys.readouterr().err
    assert f"restart interlock kept at {latch}: clear it with `sarcd --clear-interlock " \
           f"{latch}` once the machine has been checked" in said

    rc, frames = run(tmp_path, latch)
    assert rc == 1
    assert frames == []  # not a Sync, not a command: the drives were left as they were
    said = capsys.readouterr().err
    assert f"restart interlock: {latch}: the run of pid {os.getpid()} tripped at" in said
    assert "DriveFault on node 1" in said and f"sarcd --clear-interlock {latch}" in said
    assert json.loads(latch.read_text()) == record  # a refused start changes nothing

    assert cli.main(["--clear-interlock", str(latch)]) == 0 and not latch.exists()
    rc, frames = run(tmp_path, latch, signum=signal.SIGTERM)
    assert rc == 0
    record = json.loads(latch.read_text())  # an orderly end says so, with this boot's id
    assert record["state"] == "stopped" and record["boot_id"] == boot_id() is not None
    cmds = commands(frames)
    assert any(c["Enable"] == 1 for c in cmds) and off(cmds[-1])


def test_a_crash_leaves_the_running_record_and_blocks_the_next_start(tmp_path, monkeypatch):
    latch = tmp_path / "interlock.json"

    def crash(self, duration=None):
        assert json.loads(latch.read_text())["state"] == "running"  # written before the run
        raise RuntimeError("a bug in the loop")

    monkeypatch.setattr(Daemon, "run", crash)
    with pytest.raises(RuntimeError, match="a bug"):
        run(tmp_path, latch)
    assert json.loads(latch.read_text())["state"] == "running"
    monkeypatch.undo()
    with pytest.raises(InterlockEngagedError, match="never ended in order"):
        RestartInterlock(latch).check()
    rc, frames = run(tmp_path, latch)
    assert rc == 1 and frames == []


def test_after_an_orderly_end_a_start_passes_in_this_boot_and_not_after_a_reboot(
        tmp_path, capsys, monkeypatch):
    latch = tmp_path / "interlock.json"
    rc, frames = run(tmp_path, latch, duration=0.5)
    assert rc == 0 and json.loads(latch.read_text())["state"] == "stopped"
    assert any(c["Enable"] == 1 for c in commands(frames))
    rc, frames = run(tmp_path, latch, duration=0.5)  # systemctl restart: the same boot
    assert rc == 0 and any(c["Enable"] == 1 for c in commands(frames))
    # The machine rebooted (or lost power, or a UPS shut it down in order): a new boot id.
    monkeypatch.setattr(interlock_module, "boot_id", lambda: "another-boot")
    capsys.readouterr()
    rc, frames = run(tmp_path, latch, duration=0.5)
    assert rc == 1 and frames == []
    assert "stopped in order at" in capsys.readouterr().err
    monkeypatch.setattr(interlock_module, "boot_id", lambda: None)  # unreadable: not this boot
    with pytest.raises(InterlockEngagedError, match="the machine has restarted since"):
        RestartInterlock(latch).check()


def test_an_interlock_that_cannot_be_written_refuses_the_start(tmp_path, capsys):
    latch = tmp_path / "no-such-dir" / "interlock.json"
    rc, frames = run(tmp_path, latch)
    assert rc == 1 and frames == [] and not latch.exists()
    assert f"restart interlock: [Errno 2] No such file or directory: '{latch}.lock'" in \
        capsys.readouterr().err


def test_a_second_run_or_a_clear_is_refused_while_a_run_holds_the_interlock(tmp_path, capsys):
    latch = tmp_path / "interlock.json"
    holder = RestartInterlock(latch)  # another process's run, as far as flock goes
    holder.acquire()
    holder.engage("running", channel="can0")
    try:
        rc, frames = run(tmp_path, latch)
        assert rc == 1 and frames == []
        assert f"restart interlock: {latch}: a run holds it (pid {os.getpid()}, running); " \
               "stop it first" in capsys.readouterr().err
        assert cli.main(["--clear-interlock", str(latch)]) == 1
        assert "cannot clear the interlock: " in capsys.readouterr().err
        assert json.loads(latch.read_text())["state"] == "running"  # the live run's record
    finally:
        holder.unlock()
    assert cli.main(["--clear-interlock", str(latch)]) == 0 and not latch.exists()


@pytest.mark.parametrize("flag", ["--restart-interlock", "--clear-interlock"])
def test_an_empty_path_is_a_usage_error_not_a_run_without_interlock(flag, capsys):
    assert cli.main(["--iface", "nosuch0", flag, ""]) == 2
    assert f"{flag}: an empty path" in capsys.readouterr().err


def test_a_bus_that_does_not_open_leaves_the_record_as_it_was(tmp_path):
    latch = tmp_path / "interlock.json"
    assert cli.main(["--iface", "nosuch0", "--restart-interlock", str(latch)]) == 1
    assert not latch.exists()  # no drive was touched: nothing to acknowledge
    RestartInterlock(latch).stopped()
    before = latch.read_text()
    assert cli.main(["--iface", "nosuch0", "--restart-interlock", str(latch)]) == 1
    assert latch.read_text() == before


@pytest.mark.parametrize("content", [b"{half a reco", b"\xff\xfe not text"])
def test_an_unreadable_file_still_engages_and_can_be_cleared(tmp_path, content):
    latch = tmp_path / "interlock.json"
    latch.write_bytes(content)
    with pytest.raises(InterlockEngagedError, match="unreadable interlock file"):
        RestartInterlock(latch).check()
    rc, frames = run(tmp_path, latch)
    assert rc == 1 and frames == []
    assert cli.main(["--clear-interlock", str(latch)]) == 0 and not latch.exists()


def test_clear_interlock_says_what_it_cleared_and_runs_nothing(tmp_path, capsys):
    latch = tmp_path / "interlock.json"
    RestartInterlock(latch).engage("fault", fault="FeedbackLost", node=3, detail="silent")
    assert cli.main(["--clear-interlock", str(latch), "--duration", "1"]) == 2
    assert latch.exists()
    assert "--clear-interlock clears an interlock and runs nothing: --duration does not " \
           "apply" in capsys.readouterr().err
    assert cli.main(["--clear-interlock", str(latch), "--config", "x.yaml", "--check-config",
                     "y.yaml"]) == 2
    assert "runs nothing: --config, --check-config do not apply" in capsys.readouterr().err
    assert cli.main(["--clear-interlock", str(latch)]) == 0 and not latch.exists()
    said = capsys.readouterr().err
    assert f"{latch} cleared: the run of pid {os.getpid()} tripped at" in said
    assert "FeedbackLost on node 3 (silent)" in said
    assert cli.main(["--clear-interlock", str(latch)]) == 0
    assert f"{latch}: no interlock to clear" in capsys.readouterr().err
    latch.mkdir()  # something that is not a file where it should be: cannot be cleared
    assert cli.main(["--clear-interlock", str(latch)]) == 1
    assert "cannot clear the interlock: " in capsys.readouterr().err and latch.is_dir()
    assert cli.main(["--check-config", str(ROOT / "config/sarcd.yaml"),
                     "--restart-interlock", str(latch)]) == 2


def test_the_unit_starts_sarcd_with_the_interlock_in_its_state_directory() -> None:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(ROOT / "systemd" / "sarcd@.service")
    svc = unit["Service"]
    # Relative: WorkingDirectory is the instance's StateDirectory, kept across reboots.
    assert "--restart-interlock interlock.json" in svc["ExecStart"]
    assert svc["StateDirectory"] == "sarcd/%i" and svc["WorkingDirectory"] == "%S/sarcd/%i"
    args = cli.parser().parse_args(svc["ExecStart"].split()[1:])
    assert args.restart_interlock == "interlock.json"


def test_describe_says_how_the_last_run_ended_from_whatever_the_record_holds() -> None:
    assert describe({"state": "fault", "pid": 7, "time": "T", "fault": "DriveFault",
                     "node": 0, "detail": "d"}) == \
        "the run of pid 7 tripped at T: DriveFault on node 0 (d)"
    assert describe({"state": "fault", "pid": 7, "time": "T", "node": None}) == \
        "the run of pid 7 tripped at T: a fault"
    assert describe({"state": "fault"}) == "the run of pid ? tripped at ?: a fault"
    assert describe({"state": "running", "pid": 9, "time": "T"}) == \
        "the run of pid 9 started at T never ended in order (killed, crashed, or the machine " \
        "lost power)"
    assert describe({}) == "the run of pid ? started at ? never ended in order (killed, " \
                           "crashed, or the machine lost power)"
    assert describe({"state": "stopped", "pid": 3, "time": "T", "boot_id": "b"}) == \
        "the run of pid 3 stopped in order at T, and the machine has restarted since (a " \
        "reboot or a loss of power)"


def test_a_record_that_is_not_an_object_or_not_json_is_unreadable(tmp_path) -> None:
    latch = RestartInterlock(tmp_path / "interlock.json")
    latch.path.write_text("[1, 2]")
    assert latch.read() == {"unreadable": "[1, 2]"}
    latch.path.write_text("x" * 300)
    assert latch.read() == {"unreadable": "x" * 200}
    assert describe(latch.read()) == f"unreadable interlock file ({'x' * 200!r})"
    long_list = "[" + "1, " * 100 + "1]"  # JSON, but not an object, and long
    latch.path.write_text(long_list)
    assert latch.read() == {"unreadable": long_list[:200]}


def test_a_trip_whose_record_cannot_be_written_says_so(tmp_path, capsys, monkeypatch):
    latch = tmp_path / "interlock.json"
    engage = RestartInterlock.engage

    def failing(self, state, **fields):
        if state == "fault":
            raise OSError(28, "No space left on device")
        engage(self, state, **fields)

    monkeypatch.setattr(RestartInterlock, "engage", failing)
    rc, _frames = run(tmp_path, latch, FaultConfig(fault_at_s=0.5, fault_kind="OverCurrent"))
    assert rc == 1
    assert json.loads(latch.read_text())["state"] == "running"  # still engaged
    assert f"restart interlock: cannot update {latch}: [Errno 28] No space left on device" in \
        capsys.readouterr().err


def test_a_lock_held_before_any_record_names_what_it_can(tmp_path) -> None:
    # A run between taking the lock and writing "running" (its bus still opening).
    holder = RestartInterlock(tmp_path / "interlock.json")
    holder.acquire()
    try:
        with pytest.raises(InterlockEngagedError) as refused:
            RestartInterlock(holder.path).acquire()
        assert str(refused.value) == f"{holder.path}: a run holds it (pid ?, starting); " \
                                     "stop it first"
    finally:
        holder.unlock()
    holder.unlock()  # a second unlock is harmless (the CLI's finally after an early unlock)
    again = RestartInterlock(holder.path)
    again.acquire()  # released: the next run takes it
    again.unlock()
    mode = os.stat(holder.lock_path).st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o644 & ~umask  # readable by an operator's tools, executable by none


def test_a_lock_that_fails_otherwise_raises_its_own_error_and_leaks_no_fd(tmp_path,
                                                                         monkeypatch) -> None:
    closed: list[int] = []
    real_close = os.close

    def flock(fd, op):
        raise OSError(5, "Input/output error")

    def close(fd):
        closed.append(fd)
        real_close(fd)

    monkeypatch.setattr(interlock_module.fcntl, "flock", flock)
    monkeypatch.setattr(interlock_module.os, "close", close)
    with pytest.raises(OSError, match="Input/output error") as failed:
        RestartInterlock(tmp_path / "interlock.json").acquire()
    assert not isinstance(failed.value, InterlockEngagedError)
    assert len(closed) == 1 and isinstance(closed[0], int)
