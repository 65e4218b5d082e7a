"""The bus a two-process bench runs on: vcan0 where the kernel has it, else python-can's
udp_multicast inside a private network namespace, the calling script re-run there (root)."""

from __future__ import annotations

import os
import sys

from sarcd.rehearsal import rig


def pick(script: str) -> rig.Bus:
    """vcan0, or the private namespace's udp_multicast; outside that namespace this re-runs
    the script inside a new one and exits with its code."""
    if rig.have_vcan():
        return rig.VCAN
    if os.environ.get(rig.INSIDE_ENV) != "1":
        if not rig.can_netns():
            sys.exit(f"{script}: no vcan0 here and no root for a private network namespace")
        cmd = rig.in_private_namespace([sys.executable, *sys.argv])
        sys.exit(os.spawnvpe(os.P_WAIT, cmd[0], cmd, {**os.environ, rig.INSIDE_ENV: "1"}))
    rig.prepare_private_namespace()
    return rig.UDP
