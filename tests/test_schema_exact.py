"""sarcd.schema on its own: every option kind it validates, each bound at and one past its
value, and every refusal word for word, on a schema made for the test (the shipped ones use
each rule somewhere; this one uses all of them side by side)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from sarcd.schema import NULL_SECTION, ConfigError, Tagged, as_dict, build, build_tagged, option


@dataclass(frozen=True)
class Inner:
    gain: float = option(1.0, gt=0.0, le=10.0, doc="a gain")


@dataclass(frozen=True)
class Circle:
    radius: float = option(1.0, ge=0.0, doc="radius")


@dataclass(frozen=True)
class Square:
    side: float = option(2.0, doc="side")


@dataclass(frozen=True)
class ShapeSpec(Tagged):
    pass


SHAPES = {"circle": Circle, "square": Square}


@dataclass(frozen=True)
class Opts:
    need: int = option(doc="a required key")
    count: int = option(3, ge=1, lt=8, doc="an integer in [1, 8)")
    ratio: float = option(0.5, gt=0.0, le=1.0, doc="a float in (0, 1]")
    name: str = option("a", choices=("a", "b"), doc="one of two")
    free: str = option("x", doc="any string")
    on: bool = option(False, doc="a switch")
    triple: tuple[float, ...] = option((1.0, 2.0, 3.0), length=3, ge=0.0, doc="three values")
    maybe: float | None = option(None, ge=0.0, doc="optional")
    inner: Inner = option(Inner(), doc="a section")
    shape: ShapeSpec = option(ShapeSpec("circle", Circle()), kinds=SHAPES, doc="tagged")


@dataclass(frozen=True)
class Checked:
    lo: float = option(0.0, doc="low")
    hi: float = option(1.0, doc="high")

    def __post_init__(self) -> None:
        if self.hi <= self.lo:
            raise ValueError(f"hi must exceed lo ({self.hi} <= {self.lo})")
        if self.hi > 100:
            raise ConfigError("", "hi", "at most 100 with this lo")


@dataclass(frozen=True)
class Odd:
    table: dict = option(None, doc="a type the schema does not take")


def refusal(data: object, cls: type = Opts, source: str = "f.yaml", prefix: str = "top") -> str:
    with pytest.raises(ConfigError) as e:
        build(cls, data, source, prefix)
    return str(e.value)


def ok(**data: object) -> Opts:
    return build(Opts, {"need": 1, **data}, "f.yaml", "top")


def test_the_defaults_and_every_kind_of_value() -> None:
    o = ok()
    assert o == Opts(need=1)
    o = ok(count=7.0, ratio=1, name="b", free="anything", on=True, triple=[0, 2.5, 3],
           maybe=2, inner={"gain": 10}, shape={"kind": "square", "side": -4})
    assert (o.count, type(o.count)) == (7, int)
    assert (o.ratio, type(o.ratio)) == (1.0, float)
    assert (o.name, o.free, o.on) == ("b", "anything", True)
    assert o.triple == (0.0, 2.5, 3.0) and all(type(x) is float for x in o.triple)
    assert (o.maybe, type(o.maybe)) == (2.0, float)
    assert o.inner == Inner(10.0)
    assert o.shape == ShapeSpec("square", Square(-4.0))
    assert ok(maybe=None).maybe is None


@pytest.mark.parametrize(("data", "text"), [
    ({"count": 0}, "top.count: must be at least 1, got 0"),
    ({"count": 8}, "top.count: must be less than 8, got 8"),
    ({"ratio": 0.0}, "top.ratio: must be greater than 0.0, got 0.0"),
    ({"ratio": 1.0000001}, "top.ratio: must be at most 1.0, got 1.0000001"),
    ({"ratio": math.nan}, "top.ratio: must be finite, got nan"),
    ({"ratio": -math.inf}, "top.ratio: must be finite, got -inf"),
    ({"count": 3.5}, "top.count: expected an integer, got 3.5"),
    ({"count": True}, "top.count: expected a number, got bool True"),
    ({"ratio": "half"}, "top.ratio: expected a number, got str 'half'"),
    ({"free": 5}, "top.free: expected a string, got 5"),
    ({"name": "c"}, "top.name: must be one of a, b; got 'c'"),
    ({"on": 1}, "top.on: expected true or false, got 1"),
    ({"triple": 5}, "top.triple: expected a list, got 5"),
    ({"triple": [1, 2]}, "top.triple: expected 3 values, got 2"),
    ({"triple": [1, -1, 2]}, "top.triple[1]: must be at least 0.0, got -1.0"),
    ({"maybe": -1}, "top.maybe: must be at least 0.0, got -1.0"),
    ({"maybe": "x"}, "top.maybe: expected a number, got str 'x'"),
    ({"inner": None}, f"top.inner: {NULL_SECTION}"),
    ({"inner": 3}, "top.inner: expected a mapping, got int"),
    ({"inner": {"gain": 0}}, "top.inner.gain: must be greater than 0.0, got 0.0"),
    ({"inner": {"gain": 10.5}}, "top.inner.gain: must be at most 10.0, got 10.5"),
    ({"inner": {"gian": 1}}, "top.inner.gian: unknown key (known: gain)"),
    ({"shape": None}, f"top.shape: {NULL_SECTION}"),
    ({"shape": "circle"}, "top.shape: expected a mapping with a 'kind' key"),
    ({"shape": {"radius": 1}}, "top.shape.kind: must be one of circle, square; got None"),
    ({"shape": {"kind": "oval"}}, "top.shape.kind: must be one of circle, square; got 'oval'"),
    ({"shape": {"kind": "circle", "side": 1}}, "top.shape.side: unknown key (known: radius)"),
    ({"shape": {"kind": "circle", "radius": -1}}, "top.shape.radius: must be at least 0.0, "
                                                 "got -1.0"),
    ({"bogus": 1}, "top.bogus: unknown key (known: count, free, inner, maybe, name, need, on, "
                   "ratio, shape, triple)"),
])
def test_each_refusal_names_the_file_the_key_and_the_rule(data: dict, text: str) -> None:
    assert refusal({"need": 1, **data}) == f"f.yaml: {text}"


def test_the_bounds_themselves_are_allowed() -> None:
    assert (ok(count=1).count, ok(count=7).count) == (1, 7)
    assert ok(ratio=1.0).ratio == 1.0 and ok(ratio=5e-324).ratio == 5e-324
    assert ok(inner={"gain": 10.0}).inner.gain == 10.0
    assert ok(triple=[0, 0, 0]).triple == (0.0, 0.0, 0.0)
    assert ok(maybe=0).maybe == 0.0


def test_a_missing_required_key_and_a_section_that_is_not_a_mapping() -> None:
    assert refusal({}) == "f.yaml: top.need: required key is missing"
    assert refusal([1]) == "f.yaml: top: expected a mapping, got list"
    assert refusal(None) == "f.yaml: top.need: required key is missing"  # null: the defaults
    assert build(Inner, None) == Inner()


def test_without_a_source_or_prefix_the_error_says_config_and_the_bare_key() -> None:
    with pytest.raises(ConfigError) as e:
        build(Inner, {"gain": -1})
    assert str(e.value) == "<config>: gain: must be greater than 0.0, got -1.0"
    assert (e.value.source, e.value.key) == ("<config>", "gain")
    assert e.value.reason == "must be greater than 0.0, got -1.0"
    with pytest.raises(ConfigError) as e:
        build_tagged(ShapeSpec, SHAPES, {"kind": "oval"})
    assert str(e.value) == "<config>: kind: must be one of circle, square; got 'oval'"
    with pytest.raises(ConfigError) as e:
        build_tagged(ShapeSpec, SHAPES, 3)
    assert str(e.value) == "<config>: expected a mapping with a 'kind' key"


def test_cross_field_checks_are_named_by_section_or_by_their_key() -> None:
    assert refusal({"lo": 2, "hi": 1}, Checked) == "f.yaml: top: hi must exceed lo (1.0 <= 2.0)"
    assert refusal({"hi": 200}, Checked) == "f.yaml: top.hi: at most 100 with this lo"
    assert refusal({"hi": 200}, Checked, prefix="") == "f.yaml: hi: at most 100 with this lo"
    # Raised outside build (dataclasses.replace), a check knows no source.
    assert str(ConfigError("", "hi", "why")) == "hi: why"
    assert str(ConfigError("f.yaml", "", "why")) == "f.yaml: why"


def test_a_type_the_schema_does_not_take_is_a_programming_error() -> None:
    with pytest.raises(TypeError) as e:
        build(Odd, {"table": {}}, "f.yaml", "top")
    assert str(e.value) == "unsupported option type <class 'dict'> for top.table"


def test_as_dict_is_what_build_takes_back() -> None:
    o = ok(count=5, triple=[1, 2, 3], maybe=1.5, inner={"gain": 2},
           shape={"kind": "square", "side": 3})
    d = as_dict(o)
    assert d == {"need": 1, "count": 5, "ratio": 0.5, "name": "a", "free": "x", "on": False,
                 "triple": [1.0, 2.0, 3.0], "maybe": 1.5, "inner": {"gain": 2.0},
                 "shape": {"kind": "square", "side": 3.0}}
    assert build(Opts, d, "f.yaml", "top") == o
