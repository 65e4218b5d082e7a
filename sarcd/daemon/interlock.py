"""The restart interlock: a file that says how the last run on a bus ended, so that a start
after anything but an orderly stop in this boot does not enable the drives until an operator
has cleared it.

A start clears the drives' latched faults and enables them. After a trip, a crash, a watchdog
kill or a loss of power, orderly or not (a reboot, a UPS shutting the host down on mains loss),
that restart must be a person's decision (EN 60204-1, 7.5: no automatic restart where it could
cause a hazard). So a run holds a lock beside the file for as long as it lives (a second sarcd,
or a clear, on the same file is refused while it does), writes "running" once the bus is open,
rewrites it with the fault on a trip, and "stopped" with the kernel's boot id on an orderly end
(exit 0). A start passes only on no file, or on "stopped" in this same boot; anything else waits
for ``sarcd --clear-interlock``. Whatever kills the process leaves the record as it was.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


class InterlockEngagedError(RuntimeError):
    """The interlock is engaged, or another run holds it: what the file says, for the
    operator."""


def boot_id() -> str | None:
    """This boot's id (the kernel's, new at every boot); None where it cannot be read."""
    try:
        return BOOT_ID.read_text().strip() or None
    except OSError:
        return None


@dataclass
class RestartInterlock:
    path: Path
    _lock: int | None = field(default=None, repr=False)

    @property
    def lock_path(self) -> Path:
        return self.path.with_name(self.path.name + ".lock")

    def acquire(self) -> None:
        """Hold the lock beside the file until this process ends (or ``unlock``); raise
        InterlockEngagedError if another process holds it."""
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            record = self.read() or {}
            raise InterlockEngagedError(
                f"{self.path}: a run holds it (pid {record.get('pid', '?')}, "
                f"{record.get('state', 'starting')}); stop it first") from None
        except OSError:
            os.close(fd)
            raise
        self._lock = fd

    def unlock(self) -> None:
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None

    def read(self) -> dict[str, Any] | None:
        """What the file says; None if there is none. A file that cannot be parsed still
        engages the interlock (its text is returned under ``unreadable``)."""
        try:
            text = self.path.read_bytes().decode("utf-8", "replace")
        except FileNotFoundError:
            return None
        try:
            record = json.loads(text)
        except json.JSONDecodeError:
            return {"unreadable": text[:200]}
        return record if isinstance(record, dict) else {"unreadable": text[:200]}

    def check(self) -> None:
        """Raise InterlockEngagedError unless the last run stopped in order in this boot."""
        record = self.read()
        if record is None:
            return
        if record.get("state") == "stopped" and record.get("boot_id") is not None and \
                record.get("boot_id") == boot_id():
            return
        raise InterlockEngagedError(f"{self.path}: {describe(record)}; check the machine, then "
                                    f"`sarcd --clear-interlock {self.path}` and start again")

    def engage(self, state: str, **fields: Any) -> None:
        """Write the file (atomically: a power loss leaves the old one or the new one)."""
        record = {"state": state, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  "host": socket.gethostname(), "pid": os.getpid(), **fields}
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        with open(tmp, "w") as f:
            json.dump(record, f, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        dir_fd = os.open(self.path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)

    def stopped(self) -> None:
        """An orderly end: a start in this boot passes, one after a reboot does not."""
        self.engage("stopped", boot_id=boot_id())

    def clear(self) -> dict[str, Any] | None:
        """The operator's acknowledgement: remove the record (refused while a run holds the
        lock); what it said, or None if there was none."""
        self.acquire()
        try:
            record = self.read()
            if record is not None:
                self.path.unlink()
            return record
        finally:
            self.unlock()


def describe(record: dict[str, Any]) -> str:
    """One line for the log: how the last run ended, from its record."""
    if "unreadable" in record:
        return f"unreadable interlock file ({record['unreadable']!r})"
    when = record.get("time", "?")
    pid = record.get("pid", "?")
    if record.get("state") == "fault":
        node = record.get("node")
        detail = record.get("detail")
        return f"the run of pid {pid} tripped at {when}: " \
               f"{record.get('fault') or 'a fault'}" + \
               (f" on node {node}" if node is not None else "") + \
               (f" ({detail})" if detail else "")
    if record.get("state") == "stopped":
        return f"the run of pid {pid} stopped in order at {when}, and the machine has " \
               "restarted since (a reboot or a loss of power)"
    return f"the run of pid {pid} started at {when} never ended in order " \
           "(killed, crashed, or the machine lost power)"
