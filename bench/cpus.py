"""A bench's own loop on a chosen CPU, the process's CPUs given back after."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def on_cpu(cpu: int | None) -> Iterator[None]:
    """Run the block on ``cpu`` (None: where the process may run already); afterwards the
    process may run where it could before, whatever the block did to its affinity. Processes
    started inside the block inherit the affinity of the moment."""
    every_cpu = os.sched_getaffinity(0)
    try:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        yield
    finally:
        os.sched_setaffinity(0, every_cpu)
