"""udp_multicast is used only inside a namespace whose one interface is lo: the check runs
before anything is configured or sent."""

from __future__ import annotations

import subprocess

import pytest

from sarcd.rehearsal import rig

IP_LINK = {
    "lo": "1: lo: <LOOPBACK> mtu 65536 qdisc noop state DOWN mode DEFAULT group default qlen 1000"
          "\\    link/loopback 00:00:00:00:00:00 brd 00:00:00:00:00:00\n",
    "eth0": "2: eth0@if7: <BROADCAST,MULTICAST,UP,LOWER_UP> mtu 1500 qdisc noqueue state UP "
            "mode DEFAULT group default\\    link/ether 02:42:ac:11:00:02 brd ff:ff:ff:ff:ff:ff "
            "link-netnsid 0\n",
}


def fake_ip(monkeypatch: pytest.MonkeyPatch, names: list[str]) -> list[list[str]]:
    ran: list[list[str]] = []

    def run(cmd: list[str], **_kw: object) -> subprocess.CompletedProcess:
        ran.append(cmd)
        out = "".join(IP_LINK[n] for n in names) if cmd[:3] == ["ip", "-o", "link"] else ""
        return subprocess.CompletedProcess(cmd, 0, out, "")

    monkeypatch.setattr(rig.subprocess, "run", run)
    return ran


def test_a_namespace_with_another_interface_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    ran = fake_ip(monkeypatch, ["lo", "eth0"])
    with pytest.raises(rig.RigError, match=r"refusing udp_multicast: .*\['lo', 'eth0'\]"):
        rig.prepare_private_namespace()
    assert ran == [["ip", "-o", "link"]]  # nothing set up, no route to send on


def test_a_namespace_with_only_lo_is_set_up(monkeypatch: pytest.MonkeyPatch) -> None:
    ran = fake_ip(monkeypatch, ["lo"])
    rig.prepare_private_namespace()
    assert ran[0] == ["ip", "-o", "link"]
    assert ["ip", "route", "add", "224.0.0.0/4", "dev", "lo"] in ran
