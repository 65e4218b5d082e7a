"""Property-based tests: the codec, the configuration loader and the control law under any
input hypothesis can make up."""

from __future__ import annotations

import math
from dataclasses import replace

import hypothesis.strategies as st
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings

from sarcd import config
from sarcd.control import trajectory
from sarcd.control.base import Reference
from sarcd.daemon import Daemon, DaemonConfig
from sarcd.frames.native import FrameError, Protocol
from sarcd.schema import ConfigError
from tests import simrig
from tests.harness import daemon_config

PROTO = Protocol()
FAST = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


@st.composite
def message_values(draw: st.DrawFn) -> tuple[str, dict[str, float]]:
    name = draw(st.sampled_from(sorted(PROTO.messages)))
    codec = PROTO[name]
    values = {}
    for s in codec.signals:
        lo = s.raw_min if s.minimum is None else math.ceil((s.minimum - s.offset) / s.scale - 1e-9)
        hi = s.raw_max if s.maximum is None else math.floor((s.maximum - s.offset) / s.scale +
                                                            1e-9)
        raw = draw(st.integers(max(lo, s.raw_min), min(hi, s.raw_max)))
        values[s.name] = raw * s.scale + s.offset
    return name, values


@FAST
@given(message_values())
def test_every_encodable_value_round_trips(mv: tuple[str, dict[str, float]]) -> None:
    name, values = mv
    fid, data = PROTO.encode(name, values)
    got_name, node, got = PROTO.decode(fid, data)
    assert (got_name, node) == (name, 0 if name == "Sync" else 1)  # Sync: every node
    for s in PROTO[name].signals:
        assert got[s.name] == pytest.approx(values[s.name], abs=s.scale / 2)
    assert PROTO.db.decode_message(fid, data, decode_choices=False) == pytest.approx(got)


@FAST
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_every_payload_decodes_or_is_rejected_cleanly(fid: int, data: bytes) -> None:
    try:
        name, _node, values = PROTO.decode(fid, data)
    except FrameError as exc:
        assert exc.kind in ("unknown_id", "wrong_length", "out_of_range")
        return
    assert len(data) == PROTO[name].length
    assert all(math.isfinite(v) for v in values.values())


yaml_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
yaml_trees = st.recursive(yaml_scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=4),
    st.dictionaries(st.sampled_from(["bus", "loop", "sarc", "pd", "trajectory", "kind",
                                     "rate_hz", "K_T", "K_D", "Omega1", "safeguards",
                                     "channel", "node_id", "initial", "amplitude", "x"]),
                    kids, max_size=5)), max_leaves=12)


@FAST
@given(yaml_trees)
@example({"trajectory": {"kind": []}})  # found by this test: an unhashable kind crashed
def test_random_config_loads_or_names_the_error(tree: object) -> None:
    try:
        cfg = config.from_dict(DaemonConfig, tree, "fuzz.yaml")
    except ConfigError as exc:
        assert str(exc).startswith("fuzz.yaml")
        return
    # What loads is usable: the law and the reference can be built and give numbers.
    assert cfg.sarc.K_T > 1 and cfg.loop.rate_hz > 0
    assert all(map(math.isfinite, trajectory.make(cfg.trajectory)(1.0)))
    ctrl = config.make_controller(cfg)
    assert math.isfinite(ctrl.step(ctrl.initial(), 0.0, 0.0, 0.0, Reference(0.0, 0.0, 0.0)).current)


@FAST
@given(st.text(max_size=200))
def test_random_text_as_a_config_file(tmp_path_factory: pytest.TempPathFactory,
                                      text: str) -> None:
    f = tmp_path_factory.mktemp("fuzz") / "c.yaml"
    f.write_text(text)
    try:
        config.load(DaemonConfig, f)
    except ConfigError as exc:
        assert str(exc).startswith(str(f))
    except yaml.YAMLError:  # pragma: no cover - must have been turned into a ConfigError
        pytest.fail("a YAML error escaped the loader")


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@pytest.mark.parametrize("law", ["sarc", "pd"])
@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(finite, finite, finite, finite, finite), min_size=1,
                      max_size=30))
def test_law_outputs_stay_finite_and_bounded(law: str, steps: list) -> None:
    cfg = replace(DaemonConfig(), controller=law)
    ctrl = config.make_controller(cfg)
    limit = cfg.sarc.current_limit if law == "sarc" else cfg.pd.current_limit
    g = cfg.sarc.safeguards
    state = ctrl.initial()
    for k, (q, qdot, qd, vd, ad) in enumerate(steps):
        out = ctrl.step(state, k * 1e-3, q, qdot, Reference(qd, vd, ad))
        assert math.isfinite(out.current) and abs(out.current) <= limit
        est = ctrl.estimates(out.state)
        assert all(math.isfinite(v) for v in est.values())
        if law == "sarc":
            assert g.J_min <= est["J_hat"] <= g.J_max and est["tau_st_hat"] >= g.tau_st_min
            assert est["Bk_hat"] <= g.Bk_max
            assert all(0.0 <= est[f"psi{i}_hat"] <= g.psi_max for i in range(1, 5))
        state = out.state


def test_non_finite_law_output_trips_a_fault_and_never_reaches_the_bus() -> None:
    bus = simrig.SimBus()
    d = Daemon(bus, daemon_config(250.0), clock=bus.clock, sleep=bus.sleep)
    real = d.ctrl.step

    def poisoned(state, t, q, qdot, ref):
        out = real(state, t, q, qdot, ref)
        return out._replace(current=math.nan) if t >= 0.8 else out

    d.ctrl = type("Poisoned", (), {"step": staticmethod(poisoned),
                                   "initial": d.ctrl.initial,
                                   "estimates": d.ctrl.estimates})()
    rc = d.run(duration=3.0)
    bus.shutdown()
    s = d.summary()
    # t = 0, 4 ms, ..., 0.8 s: the 201st cycle is the first poisoned one, and the last.
    assert rc == 1 and s["faults"] == {"NonFinite": 1} and s["cycles"] == 201
    cmds = [f.values for f in bus.frames("sarcd") if f.name == "CurrentCommand"]
    assert all(math.isfinite(c["Current"]) for c in cmds)
    enabled = [c for c in cmds if c["Enable"] == 1]
    assert len(enabled) == 200  # the poisoned cycle sent its zero, never its NaN
    assert cmds[-2:] == [{"Current": 0.0, "Counter": c["Counter"], "Enable": 0}
                         for c in cmds[-2:]]
