"""The kernel receive filter on udp_multicast (sarcd.host.udp_filter): on a real socket in a
private namespace, against frames from python-can's own UdpMulticastBus, our echoes and frames
not ours never reach the socket; what python-can's user-space checks would keep still does,
and so does any datagram whose layout the filter cannot read for sure."""

from __future__ import annotations

import errno
import json
import logging
import socket
import subprocess
import sys
from pathlib import Path

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from sarcd.host import udp_filter
from sarcd.host.bus import DropOwnEchoes
from sarcd.rehearsal import rig
from tests import udp_probe

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def probed() -> dict:
    if not rig.can_netns():
        pytest.skip("needs root and unshare for a private network namespace")
    out = subprocess.run([sys.executable, "-m", "tests.udp_probe"], cwd=ROOT, timeout=120,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


@pytest.mark.netns
def test_the_kernel_takes_the_filter(probed: dict) -> None:
    assert probed["kernel_filtered"] == [True, True]


def sent_in_round_one(probed: dict) -> list[list]:
    """Every datagram of the first round, in order, as ``udp_probe.describe`` reads it."""
    over_7ff = pack_message(can.Message(arbitration_id=0x981, is_extended_id=False))
    return [*([i, ext, None] for i, ext in udp_probe.FOREIGN),
            *([0x181, False, c] for c in probed["near"]),
            udp_probe.describe(over_7ff),
            *map(udp_probe.describe, udp_probe.other_layouts() + udp_probe.not_python_can_s()),
            [0x181, False, probed["token"]], [0x0C1, False, probed["token"]],
            [0x181, False, udp_probe.SENTINEL]]


@pytest.mark.netns
def test_only_our_ids_from_others_reach_the_socket(probed: dict) -> None:
    """Of python-can's own frames, those on our IDs (standard) reach the socket; so do the
    strangers whose channel is nearly our token, and everything the filter cannot read for
    sure: other layouts, datagrams python-can would refuse, a standard ID over 0x7FF."""
    ours = [[i, False, None] for i, ext in udp_probe.FOREIGN
            if not ext and i in udp_probe.RECEIVE_IDS]
    assert ours == [[0x005, False, None], [0x0C1, False, None], [0x181, False, None]]
    over_7ff = pack_message(can.Message(arbitration_id=0x981, is_extended_id=False))
    expected = [*ours, *([0x181, False, c] for c in probed["near"]),
                udp_probe.describe(over_7ff),
                *map(udp_probe.describe,
                     udp_probe.other_layouts() + udp_probe.not_python_can_s()),
                [0x181, False, udp_probe.SENTINEL]]
    assert probed["at_socket"]["ours"] == expected


@pytest.mark.netns
def test_our_frames_reach_every_other_socket(probed: dict) -> None:
    """The filter drops our frames at our socket alone: a bus without IDs (its own token) and
    python-can's bus both get everything, ours included, in the order sent."""
    assert probed["at_socket"]["unfiltered"] == sent_in_round_one(probed)
    assert probed["at_socket"]["foreign"] == sent_in_round_one(probed)


@pytest.mark.netns
def test_recv_returns_what_python_can_s_filters_keep(probed: dict) -> None:
    """Through recv: python-can's frames on our IDs, the error frame whose flags come error
    first (ID 0x181, ours), not our own echo, then the sentinel. The two 0x183 frames the
    kernel passed up went in python-can's filter."""
    assert probed["recv"] == [[0x005, False, "01"], [0x0C1, False, "01"], [0x181, False, "01"],
                              [0x181, True, ""], [0x181, False, "ff"]]


def test_every_jump_lands_inside_the_program() -> None:
    # Far more IDs than one 8-bit conditional jump could skip, up to every standard ID.
    for ids in (None, [], [0x181], range(0x100, 0x100 + 200), range(0x800)):
        prog = udp_filter.program("sarcd-1-0123456789abcdef", ids)
        for at, (code, jt, jf, k) in enumerate(prog):
            if code & 0x07 == udp_filter.JMP:
                targets = [k] if code == udp_filter.JMP | udp_filter.JA else [jt, jf]
                assert all(at + 1 + t < len(prog) for t in targets), (ids, at)
        assert prog[-1] == (udp_filter.RET, 0, 0, udp_filter.KEEP)


@pytest.mark.parametrize(("token", "ids", "match"), [
    ("sarcd-short", None, "16 to 31 ASCII"),
    ("sarcd-" + "x" * 26, None, "16 to 31 ASCII"),
    ("sarcd-1-0123456789abcdef", [0x800], "standard 11-bit"),
    ("sarcd-1-0123456789abcdef", [-1], "standard 11-bit"),
])
def test_what_the_filter_cannot_express_is_refused(token: str, ids: list[int] | None,
                                                   match: str) -> None:
    with pytest.raises(ValueError, match=match):
        udp_filter.program(token, ids)


class Socketed(can.BusABC):
    def __init__(self) -> None:
        super().__init__(channel="239.74.163.2")
        self.channel_info = "fake udp_multicast"

    def fileno(self) -> int:
        return 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise AssertionError("not sent in this test")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def test_a_refused_filter_is_said_and_filtering_goes_on_in_user_space(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    def refuse(fd: int, insns: object) -> None:
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(udp_filter, "attach", refuse)
    with caplog.at_level(logging.WARNING):
        bus = DropOwnEchoes(Socketed(), [0x181], kernel_filter=True)
    bus.shutdown()
    assert bus.kernel_filtered is False
    assert "no kernel receive filter (Invalid argument)" in caplog.text


def test_the_kernel_checks_and_takes_the_program() -> None:
    """Any UDP socket takes a socket filter, no namespace or root needed: the kernel's own
    check of the program (every opcode, every jump inside it, a return at the end)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        udp_filter.attach(s.fileno(), udp_filter.program("sarcd-1-0123456789abcdef",
                                                         [0x005, 0x0C1, 0x181]))
        udp_filter.attach(s.fileno(), udp_filter.program("sarcd-1-0123456789abcdef"))


def test_a_program_over_the_kernel_s_limit_is_refused_not_cut() -> None:
    # Every standard ID: two instructions each, over BPF_MAXINSNS (4096).
    prog = udp_filter.program("sarcd-1-0123456789abcdef", range(0x800))
    assert len(prog) > 4096
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s, \
            pytest.raises(OSError) as exc:
        udp_filter.attach(s.fileno(), prog)
    assert exc.value.errno == errno.EINVAL


class NoFileno(Socketed):
    def fileno(self) -> int:
        raise NotImplementedError("no file descriptor")


@pytest.mark.parametrize(("inner", "ids", "reason"), [
    (Socketed, [0x800], "standard 11-bit IDs only"),  # program() refuses, nothing attached
    (NoFileno, [0x181], "no file descriptor"),
])
def test_a_filter_that_cannot_be_built_is_said_too(
        inner: type[can.BusABC], ids: list[int], reason: str,
        caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        bus = DropOwnEchoes(inner(), ids, kernel_filter=True)
    bus.shutdown()
    assert bus.kernel_filtered is False
    assert "no kernel receive filter" in caplog.text and reason in caplog.text
