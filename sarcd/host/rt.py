"""Process settings that keep a Python control loop on time.

Measured on this project's 2-core VM with a bare 1 kHz sleep loop (bench/README figures):
default scheduling woke up later than 1 ms 13 times in 10,000 (max 3.2 ms, other processes
preempting); SCHED_FIFO 50 brought the worst case to 0.2 ms, and a 1 ns timer slack took the
median lateness from ~90 to ~31 us.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
from dataclasses import dataclass

from sarcd.schema import option

log = logging.getLogger("sarcd.host.rt")

PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeConfig:
    """Each is off by default; each is reported at start, and a refusal is a warning."""

    sched_fifo_priority: int | None = option(
        None, ge=1, le=99, doc="run the loop thread SCHED_FIFO at this priority "
                               "(needs CAP_SYS_NICE or an RLIMIT_RTPRIO); null = normal")
    cpu_affinity: tuple[int, ...] | None = option(
        None, ge=0, doc="pin the process to these CPUs; null = any")
    mlockall: bool = option(False, doc="lock all pages in RAM, so no page fault stalls a cycle "
                                       "(needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)")
    timer_slack_ns: int | None = option(
        None, ge=1, le=10_000_000, doc="timer slack for this thread (Linux default 50000 ns)")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def apply(cfg: RealtimeConfig) -> dict[str, str]:
    """Apply what is asked for; returns what took effect, for the log and the summary."""
    report: dict[str, str] = {}
    if cfg.sched_fifo_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_fifo_priority))
            report["sched"] = f"SCHED_FIFO {cfg.sched_fifo_priority}"
        except (PermissionError, OSError) as exc:
            report["sched"] = f"normal (SCHED_FIFO refused: {exc.strerror or exc})"
            log.warning("SCHED_FIFO %d refused: %s; running with normal scheduling",
                        cfg.sched_fifo_priority, exc.strerror or exc)
    if cfg.cpu_affinity is not None:
        try:
            os.sched_setaffinity(0, set(cfg.cpu_affinity))
            report["cpus"] = ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))
        except OSError as exc:
            report["cpus"] = f"any (affinity refused: {exc.strerror or exc})"
            log.warning("CPU affinity %s refused: %s", cfg.cpu_affinity, exc.strerror or exc)
    if cfg.mlockall:
        libc = _libc()
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = os.strerror(ctypes.get_errno())
            report["mlockall"] = f"off (refused: {err})"
            log.warning("mlockall refused: %s", err)
        else:
            report["mlockall"] = "on"
    if cfg.timer_slack_ns is not None:
        libc = _libc()
        if libc.prctl(PR_SET_TIMERSLACK, cfg.timer_slack_ns, 0, 0, 0) != 0:
            err = os.strerror(ctypes.get_errno())
            report["timer_slack"] = f"default (refused: {err})"
            log.warning("timer slack refused: %s", err)
        else:
            report["timer_slack"] = f"{cfg.timer_slack_ns} ns"
    log.info("real-time settings: %s", ", ".join(f"{k} {v}" for k, v in report.items())
             or "none requested")
    return report


def freeze_heap() -> None:
    """Take everything allocated at start-up out of the cyclic collector's reach.

    With cantools and numpy loaded a full collection scans ~60,000 objects and takes ~16 ms,
    a gen-1 one ~0.3 ms: each is a missed control cycle at 1 kHz. After gc.freeze() only objects
    made since are scanned (measured: ~1 us), and the loop makes no reference cycles.
    """
    gc.collect()
    gc.freeze()
    log.debug("heap frozen: %d objects exempt from collection", gc.get_freeze_count())
