"""One spelling per estimate: the law's own names are the record's columns, the summary's keys
and the telemetry frames' signals, and the frames the daemon sends carry the law's values."""

from __future__ import annotations

import csv
import math
from dataclasses import replace

import can
import pytest

from sarcd.control import ESTIMATES, LAWS
from sarcd.control.base import Reference
from sarcd.daemon.telemetry import TelemetrySender
from sarcd.frames.native import STATUS, Protocol
from sarcd.link.native import NativeLink
from sarcd.rehearsal import sim
from sarcd.results.record import COLUMNS, Recorder, row, write_csv
from tests.conftest import run_summary

TELEMETRY = ("ControllerStatus", "ControllerTelemetry", "ControllerEffort")
# Every other signal of those frames: the loop's and the drive's figures, not the law's.
NOT_ESTIMATES = {"State", "FaultCode", "Overruns", "CycleRate", "MissedFeedback", "ErrorRms",
                 "CurrentRms", "CurrentPeak"}
ROBUST_BOUND = "rho_hat"  # the law's Output.rho, a record column but no adapted parameter


def _sarc_estimates() -> dict[str, float]:
    params, law = LAWS["sarc"]
    ctrl = law(params())
    state = ctrl.initial()
    for k in range(50):  # move off the initial values so each estimate differs
        t = k * 1e-3
        state = ctrl.step(state, t, 0.01 * k, 0.5, Reference(0.02 * k, 1.0, 3.0)).state
    return ctrl.estimates(state)


def test_law_names_are_c_identifiers_and_the_registry_lists_them() -> None:
    sarc = LAWS["sarc"][1].ESTIMATES
    assert ESTIMATES == sarc == ("J_hat", "Bk_hat", "tau_st_hat", "psi1_hat", "psi2_hat",
                                 "psi3_hat", "psi4_hat")
    assert all(n.isidentifier() and n.endswith("_hat") for n in ESTIMATES)
    assert LAWS["pd"][1].ESTIMATES == ()
    assert tuple(_sarc_estimates()) == sarc


def test_dbc_estimate_signals_are_the_law_names() -> None:
    proto = Protocol()
    signals = {s.name for m in TELEMETRY for s in proto[m].signals}
    on_bus = signals - NOT_ESTIMATES
    # The two 8-byte frames have room for four: the Psi weights are not on the bus.
    assert on_bus == {"J_hat", "tau_st_hat", "Bk_hat", ROBUST_BOUND}
    assert on_bus - {ROBUST_BOUND} <= set(ESTIMATES)


def test_record_columns_and_summary_keys_are_the_law_names(tmp_path) -> None:
    scn = replace(sim.load_scenario("paper"), duration=0.2)
    s = run_summary(scn)
    assert tuple(s["final_estimates"]) == ESTIMATES
    path = tmp_path / "r.csv"
    write_csv(path, s["columns"])
    header = next(csv.reader(path.open()))
    est_cols = tuple(c for c in header if c.endswith("_hat") and c != ROBUST_BOUND)
    assert est_cols == ESTIMATES
    assert [s["columns"][k][-1] for k in ESTIMATES] == \
        pytest.approx([s["final_estimates"][k] for k in ESTIMATES])
    assert run_summary(replace(scn, controller="pd"))["final_estimates"] == {}


def test_record_row_puts_each_estimate_in_its_column() -> None:
    est = _sarc_estimates()
    ctrl = LAWS["sarc"][1](LAWS["sarc"][0]())
    out = ctrl.step(ctrl.initial(), 0.0, 0.0, 0.0, Reference(0.0, 0.0, 0.0))
    rec = Recorder()
    rec.add(row(0.0, Reference(0.0, 0.0, 0.0), 0.0, 0.0, out, est))
    cols = rec.columns()
    assert len(COLUMNS) == len(cols)
    assert {k: cols[k][0] for k in ESTIMATES} == pytest.approx(est)


def _frames(send) -> dict[str, dict[str, float]]:
    proto = Protocol()
    with can.Bus(interface="virtual", channel="estimate-names", receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel="estimate-names") as rx:
        send(tx)
        got = {}
        while (msg := rx.recv(timeout=0.5)) is not None:
            name, node, values = proto.decode(msg.arbitration_id, msg.data)
            assert node == 3
            got[name] = values
    return got


def test_telemetry_frames_carry_the_law_values() -> None:
    est = _sarc_estimates()
    carried = ("J_hat", "tau_st_hat", "Bk_hat")
    assert len({round(est[k], 2) for k in carried}) == 3  # a swap of two would show

    def send(bus: can.BusABC) -> None:
        tel = TelemetrySender(bus, 0.1, lambda *a: None, with_status=True)
        tel.send(3, 1000.0, 0, {"ErrorRms": 1e-4, "CurrentRms": 1.0, "CurrentPeak": 2.0}, est,
                 0.42)
        tel.status(3, 2, 0, 0, est)

    got = _frames(send)
    assert got[STATUS]["J_hat"] == pytest.approx(est["J_hat"], abs=1e-3)
    assert got[STATUS]["tau_st_hat"] == pytest.approx(est["tau_st_hat"], abs=1e-3)
    assert got["ControllerEffort"]["Bk_hat"] == pytest.approx(est["Bk_hat"], abs=0.01)
    assert got["ControllerEffort"]["rho_hat"] == pytest.approx(0.42, abs=1e-3)


def test_native_heartbeat_carries_the_law_values() -> None:
    est = _sarc_estimates()

    def send(bus: can.BusABC) -> None:
        link = NativeLink(bus, {3: 16384}, clock=lambda: 0.0, send_timeout=0.1,
                          status_rate_hz=10.0, warn=lambda *a: None)
        link.heartbeat(3, 2, 0, 0, est)

    status = _frames(send)[STATUS]
    assert status["J_hat"] == pytest.approx(est["J_hat"], abs=1e-3)
    assert status["tau_st_hat"] == pytest.approx(est["tau_st_hat"], abs=1e-3)
    assert not math.isclose(status["J_hat"], 0.0)
