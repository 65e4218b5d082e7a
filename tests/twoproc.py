"""Two-process scenarios, sarcd and drive-emulator as separate processes on a real bus.

    python -m tests.twoproc SCENARIO --bus vcan|netns-udp --out DIR [--rate HZ]

Prints one JSON object. With ``netns-udp`` it re-runs itself inside ``unshare -n`` and checks
the namespace holds only ``lo`` before anything is sent. The tests in test_link_twoproc.py (host,
udp_multicast) and the vcan guest (SocketCAN vcan0) call it; every wait has a timeout.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import fields
from pathlib import Path

import can
import yaml

from sarcd.config import BusConfig
from sarcd.frames.native import Protocol
from sarcd.host.bus import open_bus
from sarcd.link.cia402 import Cia402LinkConfig
from sarcd.plant.plant import PlantParams
from sarcd.rehearsal import rig

# sarcd options every scenario passes (set from --sarcd-config).
SARCD_EXTRA: list[str] = []
# SO_TIMESTAMPNS (asm-generic/socket.h; the socket module does not name it): a received
# datagram's kernel time stamp, a struct timespec in an SCM_TIMESTAMPNS (the same number).
SO_TIMESTAMPNS = 35


def wait_for(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise rig.RigError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def running(proc: rig.Proc) -> bool:
    return "state Running" in proc.stderr()


@contextmanager
def drive_state(bus: rig.Bus) -> Iterator[Callable[[int, str], None]]:
    """A listener on the bus; ``seen(state, what)`` waits (up to START_TIMEOUT_S, the rig's
    patience) for a DriveStatus whose State is ``state``: what the drive process did, as it
    tells it, not a sleep that a stalled process outlasts."""
    proto = Protocol()
    status_id = proto.ids["DriveStatus"]
    rx = open_bus(BusConfig(interface=bus.interface, channel=bus.channel), [status_id])

    def seen(state: int, what: str) -> None:
        deadline = time.monotonic() + rig.START_TIMEOUT_S
        while time.monotonic() < deadline:
            m = rx.recv(timeout=0.1)
            if m is not None and m.arbitration_id == status_id:
                with suppress(ValueError):
                    if proto.decode(m.arbitration_id, bytes(m.data))[2]["State"] == state:
                        return
        raise rig.RigError(f"timed out after {rig.START_TIMEOUT_S:g} s waiting for {what}")

    try:
        yield seen
    finally:
        rx.shutdown()


def converge(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    return rig.run_pair(bus, out, 5.0, ["--rate", str(rate), *SARCD_EXTRA], emu)


def converge_pipelined(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    """The converge run with ``loop.pipelined: true`` added to the given sarcd config."""
    sarcd = read_config(SARCD_EXTRA)
    sarcd.setdefault("loop", {})["pipelined"] = True
    (out / "sarcd-pipelined.yaml").write_text(yaml.safe_dump(sarcd))
    return rig.run_pair(bus, out, 5.0, ["--rate", str(rate), "--config",
                                        str(out / "sarcd-pipelined.yaml")], emu)


def watchdog_on_sigkill(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    with rig.Rig(bus, out) as r:
        drive = r.start_emulator("--json", *emu, stdout=out / "emulator.json")
        d = r.start("sarcd", ["--rate", str(rate), *SARCD_EXTRA])
        wait_for(lambda: running(d), rig.START_TIMEOUT_S, "sarcd Running")
        with drive_state(bus) as seen:
            time.sleep(0.5)
            d.stop(signal.SIGKILL)
            seen(2, "the drive in Fault (its command watchdog)")
        drive.stop()
    return {"sarcd_rc": d.popen.returncode,
            "emulator": json.loads((out / "emulator.json").read_text())}


def silent_drive(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    summary = out / "summary.json"
    with rig.Rig(bus, out) as r:
        drive = r.start_emulator("--json", *emu, stdout=out / "emulator.json")
        # The default 5 misses, not the ride-through tolerance: while the drive is stopped its
        # udp socket queues every frame sarcd sends, and 125 cycles' worth overflowed it, so the
        # last frame (Enable 0), the one this test needs the drive to read, was dropped.
        trip = out / "trip.yaml"
        trip.write_text("loop:\n  max_missed_feedback: 5\n")
        d = r.start("sarcd", ["--rate", str(rate), *SARCD_EXTRA, "--config", str(trip),
                              "--summary", str(summary)])
        wait_for(lambda: running(d), rig.START_TIMEOUT_S, "sarcd Running")
        time.sleep(0.5)
        drive.popen.send_signal(signal.SIGSTOP)  # the drive goes silent mid-run
        rc = d.wait(timeout=10)
        with drive_state(bus) as seen:
            drive.popen.send_signal(signal.SIGCONT)  # it now reads what sarcd sent meanwhile
            # Disabled once it has read sarcd's last frame (Enable 0); a status it sends
            # before that says 1 (enabled) or 2 (its watchdog tripped first).
            seen(0, "the drive disabled")
        drive.stop()
    return {"sarcd_rc": rc, "summary": json.loads(summary.read_text()),
            "emulator": json.loads((out / "emulator.json").read_text())}


def bad_frames(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    summary = out / "summary.json"
    proto = Protocol()
    with rig.Rig(bus, out) as r:
        r.start_emulator(*emu)
        d = r.start("sarcd", ["--rate", str(rate), *SARCD_EXTRA, "--duration", "5",
                              "--summary", str(summary)])
        wait_for(lambda: running(d), rig.START_TIMEOUT_S, "sarcd Running")
        # Unknown ID, DriveFeedback of the wrong length, DriveStatus full of garbage.
        frames = [(0x555, b"\xde\xad\xbe\xef"), (proto.ids["DriveFeedback"], b"\x01\x02\x03"),
                  (proto.ids["DriveStatus"], b"\xff" * 8)]
        if bus is rig.VCAN:  # on SocketCAN, inject with can-utils as an engineer would
            for _ in range(5):
                for fid, data in frames:
                    subprocess.run(["cansend", bus.channel, f"{fid:03X}#{data.hex().upper()}"],
                                   check=True, timeout=10)
                time.sleep(0.05)
        else:
            inj = open_bus(BusConfig(interface=bus.interface, channel=bus.channel))
            try:
                for _ in range(5):
                    for fid, data in frames:
                        inj.send(can.Message(arbitration_id=fid, data=data,
                                             is_extended_id=False))
                    time.sleep(0.05)
            finally:
                inj.shutdown()
        rc = d.wait(timeout=30)
    return {"sarcd_rc": rc, "summary": json.loads(summary.read_text())}


@contextmanager
def candump_to(bus: rig.Bus, log: Path) -> Iterator[None]:
    """can-utils' ``candump -L`` records the bus into ``log`` around the block, with 0.3 s
    either side so that its socket is bound before the first frame and reads the last."""
    with open(log, "w") as fh:
        cap = subprocess.Popen(["candump", "-L", bus.channel], stdout=fh)
        try:
            time.sleep(0.3)
            yield
            time.sleep(0.3)
        finally:
            cap.terminate()
            cap.wait(timeout=10)


def candump_capture(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    """A run recorded by can-utils' candump -L, decoded by sarcdump, replayed by canplayer."""
    if bus is not rig.VCAN:
        raise rig.RigError("candump needs SocketCAN")
    log, replay = out / "candump.log", out / "replayed.log"
    with candump_to(bus, log):
        result = rig.run_pair(bus, out / "run", 2.0, ["--rate", str(rate), *SARCD_EXTRA], emu)
    dump = subprocess.run([*rig.tool("sarcdump"), str(log), "--quiet", "--stats", "--json",
                           "--log", str(out / "sarcdump.log")],
                          capture_output=True, text=True, timeout=120)
    # canplayer must accept sarcdump's --log: replay it onto the bus and capture it again.
    with candump_to(bus, replay):
        play = subprocess.run(["canplayer", "-I", str(out / "sarcdump.log")],
                              capture_output=True, text=True, timeout=60)
    return {"summary": result["summary"], "sarcd_rc": result["sarcd_rc"],
            "dump_rc": dump.returncode, "dump_stderr": dump.stderr[-2000:],
            "stats": json.loads(dump.stdout.splitlines()[-1])["stats"] if dump.stdout else None,
            "candump_log": str(log), "sarcdump_log": str(out / "sarcdump.log"),
            "replayed_log": str(replay), "canplayer_rc": play.returncode,
            "canplayer_stderr": play.stderr[-2000:]}


def sent_at(ancillary: list[tuple[int, int, bytes]]) -> float | None:
    """The SCM_TIMESTAMPNS of a recvmsg, in seconds (CLOCK_REALTIME); None without one."""
    for level, kind, data in ancillary:
        if (level, kind) == (socket.SOL_SOCKET, SO_TIMESTAMPNS) and len(data) >= 16:
            sec, ns = struct.unpack("qq", data[:16])
            return sec + ns * 1e-9
    return None


def notify(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    """sarcd as systemd runs it: NOTIFY_SOCKET read here, SIGHUP twice, then SIGTERM."""
    sock_path = out / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(0.05)
    # Each datagram stamped by the kernel in sarcd's sendto (AF_UNIX stamps at send when the
    # receiver asked for it): when sarcd sent it, whatever this reader's own stalls.
    sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    # (time read here, CLOCK_MONOTONIC; message; time sent, CLOCK_REALTIME or None)
    got: list[tuple[float, str, float | None]] = []

    def drain(seconds: float, until: str | None = None, count: int = 0) -> None:
        """Read for ``seconds``, and on (up to START_TIMEOUT_S) until ``count`` messages
        holding ``until`` have come: a reply sarcd was late with is still waited for."""
        end = time.monotonic() + seconds
        deadline = end + rig.START_TIMEOUT_S
        while time.monotonic() < end or (
                until is not None and sum(until in m for _, m, _ in got) < count and
                time.monotonic() < deadline):
            with suppress(TimeoutError):
                msg, anc, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(16))
                got.append((time.monotonic(), msg.decode(), sent_at(anc)))

    cfg = out / "sarcd.yaml"
    # The host tests' tolerance of this VM's stalls (tests/fixtures/sarcd-netns.yaml), kept
    # in every version of the file: a change of loop: would be refused as needing a restart.
    tolerant = "loop:\n  max_missed_feedback: 125\n"
    cfg.write_text(tolerant + "sarc:\n  K_D: 2.5\n")
    env = {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "200000"}
    marks: dict[str, float] = {}
    with rig.Rig(bus, out) as r:
        r.start_emulator(*emu)
        d = r.start("sarcd", ["--rate", str(rate), "--config", str(cfg), "--summary",
                              str(out / "summary.json")], env=env)  # its own config file
        drain(0.0, "READY=1", 1)
        marks["running_logged"] = time.monotonic() if running(d) else -1.0
        drain(1.0)
        cfg.write_text(tolerant + "sarc:\n  K_D: 3.0\n")  # a gain: applied, adaptation kept
        marks["hup_good"] = time.monotonic()
        # Each SIGHUP once sarcd has answered the one before (RELOADING=1, then READY=1 with
        # its state): two signals sarcd was too late to tell apart would be one reload.
        d.popen.send_signal(signal.SIGHUP)
        drain(0.7, "READY=1", 2)
        cfg.write_text(tolerant + "sarc:\n  K_T: 0.5\n")  # invalid: K_T must exceed 1
        d.popen.send_signal(signal.SIGHUP)
        drain(0.7, "READY=1", 3)
        cfg.write_text(tolerant + "counts_per_rev: 4096\n")  # valid, but needs a restart
        d.popen.send_signal(signal.SIGHUP)
        drain(0.7, "READY=1", 4)
        marks["term"] = time.monotonic()
        d.popen.send_signal(signal.SIGTERM)
        rc = d.wait(timeout=30)
        drain(0.3)
    sock.close()
    return {"sarcd_rc": rc, "messages": got, "marks": marks, "log": d.stderr(),
            "summary": json.loads((out / "summary.json").read_text())}


def top_json(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    """sarcdump --top --json on the bus while the pair runs, its window over the whole run."""
    snaps = out / "top.jsonl"
    with open(snaps, "w") as fh:
        top = subprocess.Popen([*rig.tool("sarcdump"), bus.channel, "--interface", bus.interface,
                                "--top", "--json", "--window", "600", "--interval", "0.5"],
                               stdout=fh, stderr=subprocess.PIPE, text=True)
        try:  # its first (empty) snapshot: it is listening
            wait_for(lambda: snaps.stat().st_size > 0, rig.START_TIMEOUT_S, "sarcdump --top")
            result = rig.run_pair(bus, out / "run", 3.0, ["--rate", str(rate), *SARCD_EXTRA],
                                  emu)
            time.sleep(0.5)
        finally:
            top.send_signal(signal.SIGTERM)
            _, err = top.communicate(timeout=30)
    return {"summary": result["summary"], "sarcd_rc": result["sarcd_rc"],
            "top_rc": top.returncode, "top_stderr": err[-2000:],
            "snapshots": [json.loads(ln) for ln in snaps.read_text().splitlines()]}


# Axes on one bus, node n: its own reference and motor (node 1 the paper's).
AXES = {1: ({"kind": "cosine", "amplitude": 0.2, "omega": 5.0, "offset": -0.2}, {}),
        2: ({"kind": "sine", "amplitude": 0.3, "omega": 2.0}, {"J": 1.2, "B": 6.0}),
        3: ({"kind": "cosine", "amplitude": 0.1, "omega": 3.0, "offset": 0.1}, {"J": 3.0}),
        4: ({"kind": "sine", "amplitude": 0.2, "omega": 4.0}, {"J": 1.5, "B": 12.0})}
AXES_DURATION = 5.0


def plant_rate(n: int, configured: float) -> float:
    """Each of n plants in one emulator process integrates at 1/n of the configured rate, so
    the process does the work of one drive: four plants at 20 kHz each did not keep real time
    on this 2-core VM beside sarcd. Never below the schema's floor (1 kHz): the vcan guest's
    1 kHz plants stay at 1 kHz, and the emulator there lags now and then (the run rides
    through its misses). The tests' simulator runs use the same rate."""
    floor = next(f for f in fields(PlantParams) if f.name == "rate_hz").metadata["ge"]
    return max(floor, configured / n)


def two_axes(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    return several_axes(2, bus, out, rate, emu)


def four_axes(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    return several_axes(4, bus, out, rate, emu)


def several_axes(n: int, bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    """One sarcd for n axes (its ``axes:``), one drive-emulator --nodes 1..n for all."""
    axes = {k: v for k, v in AXES.items() if k <= n}
    # These runs are about tracking: like config/sarcd-vm.yaml, they ride through this VM's
    # stalls (100 missed cycles, a 200 ms drive watchdog); the trips have their own tests.
    sarcd = read_config(SARCD_EXTRA)
    loop = sarcd.setdefault("loop", {})
    loop["max_missed_feedback"] = max(loop.get("max_missed_feedback", 0), 100)
    sarcd["axes"] = [{"node_id": k, "trajectory": traj} for k, (traj, _) in axes.items()]
    drive = read_config(emu)
    watchdog = drive.setdefault("drive", {})
    watchdog["watchdog_ms"] = max(watchdog.get("watchdog_ms", 0.0), 200.0)
    plant = drive.get("plant", {})
    plant["rate_hz"] = plant_rate(n, plant.get("rate_hz", 20000.0))
    drive["axes"] = [{"node_id": k, "plant": {**plant, "motor": {**plant.get("motor", {}),
                                                                  **motor}}}
                     for k, (_, motor) in axes.items()]
    (out / "sarcd-axes.yaml").write_text(yaml.safe_dump(sarcd))
    (out / "emulator-axes.yaml").write_text(yaml.safe_dump(drive))
    nodes = ",".join(map(str, axes))
    return rig.run_pair(bus, out, AXES_DURATION,
                        ["--rate", str(rate), "--config", str(out / "sarcd-axes.yaml")],
                        ["--config", str(out / "emulator-axes.yaml"), "--nodes", nodes])


def converge_profile(profile: str, bus: rig.Bus, out: Path, rate: float, emu: list[str],
                     sampling: str = "streamed") -> dict:
    """The converge run over another drive profile: sarcd's ``link:`` and drive-emulator's
    ``profile:`` over the given configs, the drive's stream and watchdogs matched to the rate
    and to the configs' ride-through of this VM's stalls. On vcan (the guest) the run is
    captured by can-utils' ``candump -L``: ``candump_log`` in the result."""
    sarcd = read_config(SARCD_EXTRA)
    drive = read_config(emu)
    # The native drive's section is refused under another profile: its watchdog becomes the
    # CiA 402 drive's SYNC timeout (an ODrive has its own).
    native = drive.pop("drive", {})
    # The emulated guest stalls a process for 0.6 s at times (tests/test_odrive_vcan.py): its
    # heartbeat watches get ten times the host's slack; the loop's own misses stay as
    # configured (sarcd-guest.yaml).
    slow = 10.0 if bus is rig.VCAN else 1.0
    if profile == "cia402":
        top = {f.name: f.metadata.get("le") for f in fields(Cia402LinkConfig)}
        sarcd["link"] = {"kind": "cia402", "sdo_timeout": min(1.0 * slow, top["sdo_timeout"]),
                         "state_timeout": min(2.0 * slow, top["state_timeout"]),
                         "consumer_ms": round(300 * slow)}
        drive["profile"] = {"kind": "cia402", "sync_timeout_ms":
                            native.get("watchdog_ms", 50.0) * slow}
    else:
        sarcd["link"] = {"kind": "odrive", "encoder_ms": 1e3 / rate, "heartbeat_ms": 20.0,
                         "sampling": sampling, "heartbeat_timeout": 0.5 * slow}
        drive["profile"] = {"kind": "odrive", "heartbeat_ms": 20.0,
                            "encoder_ms": 1e3 / rate if sampling == "streamed" else 0.0}
    name = f"{profile}-{sampling}" if profile == "odrive" else profile
    (out / f"sarcd-{name}.yaml").write_text(yaml.safe_dump(sarcd))
    (out / f"emulator-{name}.yaml").write_text(yaml.safe_dump(drive))

    def pair() -> dict:
        return rig.run_pair(bus, out, 5.0, ["--rate", str(rate), "--config",
                                            str(out / f"sarcd-{name}.yaml")],
                            ["--config", str(out / f"emulator-{name}.yaml")])

    if bus is not rig.VCAN:
        return pair()
    log = out / f"candump-{name}.log"
    with candump_to(bus, log):
        result = pair()
    return {**result, "candump_log": str(log)}


def converge_cia402(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    return converge_profile("cia402", bus, out, rate, emu)


def converge_odrive(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    return converge_profile("odrive", bus, out, rate, emu)


def converge_odrive_rtr(bus: rig.Bus, out: Path, rate: float, emu: list[str]) -> dict:
    return converge_profile("odrive", bus, out, rate, emu, sampling="rtr")


def read_config(args: list[str]) -> dict:
    """The YAML of a ``--config FILE`` among these arguments, or an empty mapping."""
    if "--config" not in args:
        return {}
    return yaml.safe_load(Path(args[args.index("--config") + 1]).read_text()) or {}


SCENARIOS = {"converge": converge, "converge_pipelined": converge_pipelined,
             "converge_cia402": converge_cia402,
             "converge_odrive": converge_odrive, "converge_odrive_rtr": converge_odrive_rtr,
             "two_axes": two_axes, "four_axes": four_axes,
             "watchdog_on_sigkill": watchdog_on_sigkill,
             "silent_drive": silent_drive, "bad_frames": bad_frames,
             "candump_capture": candump_capture, "notify": notify, "top_json": top_json}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", choices=sorted(SCENARIOS))
    ap.add_argument("--bus", choices=("vcan", "netns-udp"), required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--sarcd-config", help="sarcd.yaml for the runs")
    ap.add_argument("--emulator-config", help="emulator.yaml for the runs")
    args = ap.parse_args()
    if args.bus == "netns-udp" and os.environ.get(rig.INSIDE_ENV) != "1":
        cmd = rig.in_private_namespace([sys.executable, "-m", "tests.twoproc", *sys.argv[1:]])
        return os.spawnvpe(os.P_WAIT, cmd[0], cmd, {**os.environ, rig.INSIDE_ENV: "1"})
    if args.bus == "netns-udp":
        rig.prepare_private_namespace()
    bus = rig.VCAN if args.bus == "vcan" else rig.UDP
    out = Path(args.out).resolve()  # the processes run in it: their paths must not be relative
    out.mkdir(parents=True, exist_ok=True)
    emu = ["--config", str(Path(args.emulator_config).resolve())] if args.emulator_config else []
    if args.sarcd_config:  # the rate flag still wins over the file
        SARCD_EXTRA.extend(["--config", str(Path(args.sarcd_config).resolve())])
    result = SCENARIOS[args.scenario](bus, out, args.rate, emu)
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
