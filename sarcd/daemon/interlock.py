"""The restart interlock: a file that says the last run on a bus did not end in order, so that
the next start does not enable the drives until an operator has cleared it.

A start clears the drives' latched faults and enables them. After a trip, a crash, a watchdog
kill or a power loss, that restart must be a person's decision, not a boot's (EN 60204-1, 7.5:
no automatic restart where it could cause a hazard). So the file is written before the bus is
opened ("running"), rewritten with the fault when a run trips, and removed only by an orderly
end (exit 0: a stop signal, --duration) or by ``sarcd --clear-interlock``. Whatever killed the
process leaves it in place.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class InterlockEngagedError(RuntimeError):
    """The interlock is engaged: what the file says, for the operator."""


@dataclass(frozen=True)
class RestartInterlock:
    path: Path

    def read(self) -> dict[str, Any] | None:
        """What the file says; None if there is none. A file that cannot be parsed still
        engages the interlock (its text is returned under ``unreadable``)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        try:
            record = json.loads(text)
        except json.JSONDecodeError:
            return {"unreadable": text[:200]}
        return record if isinstance(record, dict) else {"unreadable": text[:200]}

    def check(self) -> None:
        """Raise InterlockEngagedError if the last run did not end in order."""
        record = self.read()
        if record is None:
            return
        raise InterlockEngagedError(f"{self.path}: {describe(record)}; check the machine, then "
                          f"`sarcd --clear-interlock {self.path}` and start again")

    def engage(self, state: str, **fields: Any) -> None:
        """Write the file (atomically: a power loss leaves the old one or the new one)."""
        record = {"state": state, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  "host": socket.gethostname(), "pid": os.getpid(), **fields}
        tmp = self.path.with_name(self.path.name + ".tmp")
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

    def release(self) -> None:
        self.path.unlink(missing_ok=True)


def describe(record: dict[str, Any]) -> str:
    """One line for the log: how the last run ended, from its record."""
    if "unreadable" in record:
        return f"unreadable interlock file ({record['unreadable']!r})"
    when = record.get("time", "?")
    if record.get("state") == "fault":
        node = record.get("node")
        detail = record.get("detail")
        return f"the run of pid {record.get('pid', '?')} tripped at {when}: " \
               f"{record.get('fault') or 'a fault'}" + \
               (f" on node {node}" if node is not None else "") + \
               (f" ({detail})" if detail else "")
    return f"the run of pid {record.get('pid', '?')} started at {when} never ended in order " \
           "(killed, crashed, or the machine lost power)"
