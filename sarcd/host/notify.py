"""The systemd notification protocol (sd_notify(3)): READY, WATCHDOG, STOPPING, STATUS.

A datagram of ``KEY=VALUE`` lines to the AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a path, or
an abstract name written with a leading ``@``). Without the variable every call is a no-op, so
sarcd runs the same outside systemd. ``$WATCHDOG_USEC`` (set by ``WatchdogSec=``) gives the
interval; pings go at half of it, as sd_watchdog_enabled(3) advises.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger("sarcd")


class Notifier:
    def __init__(self, env: Mapping[str, str] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        env = os.environ if env is None else env
        self.addr = env.get("NOTIFY_SOCKET") or None
        if self.addr and self.addr.startswith("@"):
            self.addr = "\0" + self.addr[1:]
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        # WATCHDOG_PID names the process the watchdog is meant for; another one must not ping.
        mine = pid is None or pid == str(os.getpid())
        self.watchdog_interval = int(usec) / 2e6 if usec and usec.isdigit() and mine else None
        self.sock: socket.socket | None = None
        if self.addr:
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.clock = clock or time.monotonic
        self._next_ping = 0.0
        self.ready_sent = False
        self.failures = 0

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def send(self, **fields: str | int) -> None:
        if self.sock is None:
            return
        msg = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            self.sock.sendto(msg, self.addr)
        except OSError as exc:  # systemd gone or socket full: the service goes on
            self.failures += 1
            if self.failures == 1:
                log.warning("sd_notify to %s failed: %s", self.addr, exc)

    def ready(self, status: str) -> None:
        if not self.ready_sent:
            self.ready_sent = True
            self.send(READY=1, STATUS=status, MAINPID=os.getpid())

    def status(self, status: str) -> None:
        self.send(STATUS=status)

    def watchdog(self) -> None:
        """Call from every healthy cycle; sends at most one ping per half interval."""
        if self.watchdog_interval is None or self.sock is None:
            return
        now = self.clock()
        if now >= self._next_ping:
            self._next_ping = now + self.watchdog_interval
            self.send(WATCHDOG=1)

    def stopping(self, status: str) -> None:
        self.send(STOPPING=1, STATUS=status)

    def reloading(self) -> None:
        # MONOTONIC_USEC lets Type=notify-reload match this to the SIGHUP it sent.
        self.send(RELOADING=1, STATUS="reloading configuration",
                  MONOTONIC_USEC=time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000)

    def reloaded(self, status: str) -> None:
        self.send(READY=1, STATUS=status)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
