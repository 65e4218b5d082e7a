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


def python_can_s(i: int, ext: bool = False, channel: str | None = None) -> bytes:
    return pack_message(can.Message(arbitration_id=i, is_extended_id=ext, channel=channel))


def sent_in_round_one(probed: dict) -> list[list]:
    """Every datagram of the first round, in order, as ``udp_probe.describe`` reads it."""
    return [*([i, ext, None] for i, ext in udp_probe.FOREIGN),
            *([0x181, False, c] for c in probed["near"]),
            udp_probe.describe(python_can_s(0x981)),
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
    expected = [*ours, *([0x181, False, c] for c in probed["near"]),
                udp_probe.describe(python_can_s(0x981)),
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


TOKEN = "sarcd-1-0123456789abcdef"
# sarcd's tokens, "sarcd-<pid>-<16 hex>", are 24 to 30 characters: every length modulo 4.
TOKENS = [f"sarcd-{pid}-0123456789abcdef" for pid in (1, 12, 123, 1234)]


def through_filter(datagrams: list[bytes], ids: list[int] | None,
                   token: str = TOKEN) -> list[bytes]:
    """The datagrams a socket with the filter gets, in order: the same program on a plain UDP
    socket over loopback (unicast, in this process: no namespace, no root), read up to a
    last frame on ID 0x181."""
    end = python_can_s(0x181, channel=udp_probe.SENTINEL)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(udp_probe.READ_TIMEOUT_S)
        udp_filter.attach(rx.fileno(), udp_filter.program(token, ids))
        for d in [*datagrams, end]:
            tx.sendto(d, rx.getsockname())
        out = []
        while (d := rx.recv(4096)) != end:
            out.append(d)
    return out


def near(token: str) -> list[str]:
    """Channels that are nearly the token: each character changed in turn, one more in front,
    one more behind."""
    other = [token[:i] + ("x" if c != "x" else "y") + token[i + 1:] for i, c in enumerate(token)]
    return [*other, "x" + token, token + "x"]


# Datagrams the filter must pass up whatever the IDs: standard IDs over 0x7FF (python-can
# refuses them on the way in), an empty map where the ID goes, the layouts of udp_probe.
UNREADABLE = [python_can_s(0x800), python_can_s(0x981),
              python_can_s(0x183).replace(b"\xcd\x01\x83", b"\x80"),
              *udp_probe.other_layouts(), *udp_probe.not_python_can_s()]


@pytest.mark.parametrize("token", TOKENS, ids=lambda t: f"{len(t)} characters")
@pytest.mark.parametrize("ids", [udp_probe.RECEIVE_IDS, None], ids=["our IDs", "every ID"])
def test_the_program_drops_only_our_echoes_and_other_ids(ids: list[int] | None,
                                                         token: str) -> None:
    foreign = [python_can_s(i, ext) for i, ext in udp_probe.FOREIGN]
    kept = [d for d, (i, ext) in zip(foreign, udp_probe.FOREIGN, strict=True)
            if ids is None or (not ext and i in ids)]
    strangers = [python_can_s(0x181, channel=c) for c in near(token)]
    ours = [python_can_s(i, channel=token) for i in (0x005, 0x0C1, 0x181, 0x183)]
    ours.append(python_can_s(0x181, ext=True, channel=token))
    assert through_filter([*foreign, *ours, *strangers, *UNREADABLE], ids, token) == \
        [*kept, *strangers, *UNREADABLE]


def test_a_datagram_too_short_for_every_load_is_passed_up() -> None:
    """The program reads at most up to the token's end after a 5-byte ID; a datagram shorter
    than that goes up whole (a load past its end would drop it), one that long is read."""
    own = python_can_s(0x1ABCDE, ext=True, channel=TOKEN)  # a uint32 ID: the longest reach
    reach = own.index(TOKEN.encode()) + len(TOKEN)
    assert through_filter([own[:reach - 1], own[:reach]], None) == [own[:reach - 1]]


@pytest.mark.parametrize("length", [16, 31])
def test_tokens_of_16_to_31_characters_are_taken(length: int) -> None:
    token = "t" * (length - 16) + "0123456789abcdef"
    assert through_filter([python_can_s(0x181, channel=token)], None, token) == []


def program_with_a_jump_over(n: int) -> udp_filter._Program:
    p = udp_filter._Program()
    p.jump(udp_filter.JEQ, 0, "far", "next")
    p.label("next")
    for _ in range(n):
        p.op(udp_filter.RET | udp_filter.K, udp_filter.KEEP)
    p.label("far")
    p.goto("end")
    p.label("end")
    p.op(udp_filter.RET | udp_filter.K, udp_filter.DROP)
    return p


def test_a_jump_out_of_reach_is_refused_not_wrapped() -> None:
    """BPF's conditional jumps skip at most 255 instructions; a label at 0 is the next one."""
    insns = program_with_a_jump_over(255).resolve()
    assert insns[0][1:3] == (255, 0) and insns[256] == (udp_filter.JMP | udp_filter.JA, 0, 0, 0)
    with pytest.raises(ValueError, match=r"BPF jump to far out of reach \(256\)"):
        program_with_a_jump_over(256).resolve()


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
    ("x" * 15, None, "16 to 31 ASCII"),
    ("x" * 32, None, "16 to 31 ASCII"),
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
