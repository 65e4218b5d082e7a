"""Two real processes, drive-emulator and sarcd, on a bus that works on this machine.

- ``vcan``: SocketCAN vcan0, where the kernel has it (any normal Linux box after
  ``modprobe vcan``; in CI, the vcan guest).
- ``netns-udp``: python-can's udp_multicast inside a private network namespace made with
  ``unshare -n``. The namespace is checked to hold only ``lo`` before anything is sent, so no
  packet can leave the machine. Needs root.

The rig starts and stops the processes; every wait has a timeout and every process it started is
killed on the way out.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

UDP_GROUP = "239.74.163.2"  # python-can's UdpMulticastBus.DEFAULT_GROUP_IPv4
INSIDE_ENV = "SARC_RIG_NETNS"
# Python start-up (imports, DBC) takes ~0.3 s here but tens of seconds in the emulated guest,
# and there past 90 s for the first process of a run with a CPU-bound process on the host.
START_TIMEOUT_S = 240.0


class RigError(RuntimeError):
    pass


def num(v: float | None) -> float:
    """A figure of sarcd's summary file, where JSON's null is a figure with no sample."""
    return float("nan") if v is None else v


def figures(d: dict[str, float | None]) -> dict[str, float]:
    """A summary's percentiles (latency_us, ...), null ones as NaN: printable as numbers."""
    return {k: num(v) for k, v in d.items()}


def have_vcan(channel: str = "vcan0") -> bool:
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
        return True
    except (OSError, AttributeError):
        return False


def can_netns() -> bool:
    return os.geteuid() == 0 and shutil.which("unshare") is not None and \
        shutil.which("ip") is not None


def only_loopback() -> list[str]:
    """Interface names in this namespace (``ip -o link``)."""
    out = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True, check=True,
                         timeout=10).stdout
    return [line.split(":")[1].strip().split("@")[0] for line in out.splitlines() if line]


def prepare_private_namespace() -> None:
    """Inside ``unshare -n``: refuse unless lo is alone, then route multicast to it."""
    names = only_loopback()
    if names != ["lo"]:
        raise RigError(f"refusing udp_multicast: namespace has interfaces {names}, not just lo")
    for cmd in (["ip", "link", "set", "lo", "up"], ["ip", "link", "set", "lo", "multicast", "on"],
                ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"]):
        subprocess.run(cmd, check=True, timeout=10, capture_output=True)


def in_private_namespace(argv: Sequence[str]) -> list[str]:
    """The command line that runs ``argv`` inside a fresh network namespace."""
    return ["unshare", "-n", "--", *argv]


@dataclass
class Bus:
    interface: str
    channel: str

    def args(self) -> list[str]:
        return ["--interface", self.interface, "--iface", self.channel]


VCAN = Bus("socketcan", "vcan0")
UDP = Bus("udp_multicast", UDP_GROUP)


def tool(name: str) -> list[str]:
    """Run a console script of this project with the current interpreter."""
    modules = {"sarcd": "sarcd.cli.daemon", "drive-emulator": "drive_emulator.cli",
               "sarcdump": "sarcd.cli.dump", "sarc-sim": "sarcd.cli.sim"}
    return [sys.executable, "-m", modules[name]]


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 5.0) -> int:
        if self.popen.poll() is None:
            with suppress(ProcessLookupError):
                self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=timeout)
        return self.popen.returncode

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop(signal.SIGKILL)
            raise RigError(f"{self.name} did not finish in {timeout:g} s; see {self.log}") from None

    def stderr(self) -> str:
        return self.log.read_text() if self.log.exists() else ""


@dataclass
class Rig:
    bus: Bus
    workdir: Path
    procs: list[Proc] = field(default_factory=list)

    def start(self, name: str, args: Sequence[str], stdout: Path | None = None,
              env: dict[str, str] | None = None) -> Proc:
        log = self.workdir / f"{name}.log"
        out = open(stdout, "w") if stdout else subprocess.DEVNULL  # noqa: SIM115
        p = subprocess.Popen([*tool(name), *self.bus.args(), *args], stdout=out,
                             stderr=open(log, "w"), cwd=self.workdir,  # noqa: SIM115
                             env={**os.environ, **(env or {})})
        proc = Proc(name, p, log)
        self.procs.append(proc)
        return proc

    def start_emulator(self, *args: str, stdout: Path | None = None) -> Proc:
        proc = self.start("drive-emulator", list(args), stdout)
        deadline = time.monotonic() + START_TIMEOUT_S
        while "drive-emulator: node" not in proc.stderr():  # its start-up line: the bus is open
            if proc.popen.poll() is not None or time.monotonic() > deadline:
                raise RigError(f"drive-emulator did not start: {proc.stderr()[-2000:]}")
            time.sleep(0.02)
        return proc

    def close(self) -> None:
        for p in reversed(self.procs):
            p.stop()

    def __enter__(self) -> Rig:
        self.workdir.mkdir(parents=True, exist_ok=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_pair(bus: Bus, workdir: Path, duration: float, sarcd_args: Sequence[str] = (),
             emulator_args: Sequence[str] = (), record: bool = True) -> dict:
    """Emulator, then sarcd for ``duration`` s; returns sarcd's summary and the drive's counts.

    Without ``record`` sarcd keeps only its bounded history (keep_seconds), as a service does.
    """
    summary, rec = workdir / "summary.json", workdir / "record.csv"
    with Rig(bus, workdir) as rig:
        emu = rig.start_emulator("--json", *emulator_args, stdout=workdir / "emulator.json")
        d = rig.start("sarcd", ["--duration", str(duration), "--summary", str(summary),
                                *(["--record", str(rec)] if record else []), *sarcd_args])
        rc = d.wait(timeout=duration + START_TIMEOUT_S)
        emu.stop()
    if not summary.exists():
        raise RigError(f"sarcd exited {rc} without a summary: {d.stderr()[-2000:]}")
    result = {"sarcd_rc": rc, "summary": json.loads(summary.read_text()),
              "record": str(rec) if record else None, "bus": bus.interface,
              "logs": {"sarcd": str(d.log), "drive-emulator": str(emu.log)}}
    emu_out = (workdir / "emulator.json").read_text().strip()
    result["emulator"] = json.loads(emu_out) if emu_out else {}
    return result
