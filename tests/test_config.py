"""The generic YAML -> frozen dataclass loader (dmcd.config) on a small tree defined here.

The tree mirrors how real sections look (``from __future__ import annotations``, nested
sections, Literal, tuples, Optional, a ``__post_init__`` range check raising ConfigError)
so every message is checked with its exact source and dotted path. The round-trip
property is derandomised so the suite is deterministic.
"""

from __future__ import annotations

import dataclasses
import json
import re
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from dmcd.config import (
    apply_overrides,
    from_mapping,
    get_path,
    known_paths,
    load_yaml,
    load_yaml_text,
    to_mapping,
)
from dmcd.errors import ConfigError


@dataclass(frozen=True, slots=True)
class Gains:
    kp: float = 1.0
    ki: float = 0.0


@dataclass(frozen=True)
class Controller:
    kind: Literal["pid", "cascade"] = "pid"
    hold: Literal["on", "off", "auto"] = "auto"
    gains: Gains = field(default_factory=Gains)
    schedule: tuple[float, ...] = (1.0, 2.0)
    window: tuple[float, float] = (0.0, 1.0)
    taps: tuple[int, ...] = ()
    flags: tuple[bool, ...] = ()
    limit_nm: float | None = None
    label: str | None = None
    enabled: bool = True
    name: str = "main"

    def __post_init__(self) -> None:
        if not self.window[0] < self.window[1]:
            raise ValueError(f"window must be increasing, got {self.window}")
        if self.kind == "cascade" and not self.schedule:
            raise TypeError("a cascade needs a non-empty schedule")


@dataclass(frozen=True, slots=True)
class Split:
    eps_bw: float = 0.1
    eps_th: float = 0.5
    order: int = 3

    def __post_init__(self) -> None:
        if self.eps_bw < 0.0:
            raise ConfigError(f"eps_bw must be ≥ 0 N·m, got {self.eps_bw}")
        if self.eps_th < self.eps_bw:
            raise ConfigError(f"eps_th must be ≥ eps_bw = {self.eps_bw}, got {self.eps_th}")
        if self.order > 8:  # starts with a field name's letters, but not with the field name
            raise ValueError(f"orders above 8 overflow the filter, got {self.order}")


@dataclass(frozen=True)
class Observer:
    gain: float = 1.0


@dataclass(frozen=True)
class Root:
    period_s: float
    mode: Literal["sim", "real"] = "sim"
    cycles: int = 10
    controller: Controller = field(default_factory=Controller)
    split: Split = field(default_factory=Split)
    observer: Observer | None = None
    derived: float = field(init=False, default=0.0)


@dataclass(frozen=True)
class Inner:
    x: int


@dataclass(frozen=True)
class Outer:
    inner: Inner


def load(text: str) -> Root:
    return load_yaml_text(Root, text, source="cfg.yaml")


def raises(message: str) -> AbstractContextManager[pytest.ExceptionInfo[ConfigError]]:
    """Expect a ConfigError whose message is exactly ``message``."""
    return pytest.raises(ConfigError, match="^" + re.escape(message) + "$")


BASE = Root(period_s=0.001)


# --- from_mapping / load_yaml_text --------------------------------------------------------


def test_missing_keys_take_defaults() -> None:
    assert from_mapping(Root, {"period_s": 0.001}) == BASE
    assert load("period_s: 0.001\n") == BASE
    assert load("period_s: 0.001\ncontroller:\nsplit: {}\n") == BASE  # empty section = defaults


@pytest.mark.parametrize("text", ["", "   \n", "# only a comment\n", "---\n"])
def test_empty_yaml_is_all_defaults(text: str) -> None:
    assert load_yaml_text(Split, text, source="s.yaml") == Split()


def test_full_document_is_coerced_to_field_types() -> None:
    cfg = load(
        """
        period_s: 1          # int accepted for a float
        mode: real
        cycles: 7
        controller:
          kind: cascade
          hold: "on"
          gains: {kp: 2, ki: 0.5}
          schedule: [1, 2.5, 3]
          window: [-1, 1]
          taps: [1, 2]
          flags: [yes, off]
          limit_nm: 4
          label: ~
          enabled: no
          name: left
        split: {eps_bw: 0.2, eps_th: 0.3, order: 4}
        observer: {gain: 3}
        """.replace("\n        ", "\n")
    )
    c = cfg.controller
    assert cfg.period_s == 1.0 and type(cfg.period_s) is float
    assert (cfg.mode, cfg.cycles) == ("real", 7)
    assert (c.kind, c.hold, c.gains) == ("cascade", "on", Gains(2.0, 0.5))
    assert c.schedule == (1.0, 2.5, 3.0) and all(type(v) is float for v in c.schedule)
    assert (c.window, c.taps, c.flags) == ((-1.0, 1.0), (1, 2), (True, False))
    assert (c.limit_nm, c.label, c.enabled, c.name) == (4.0, None, False, "left")
    assert cfg.split == Split(0.2, 0.3, 4)
    assert cfg.observer == Observer(3.0)


def test_required_fields() -> None:
    with raises("cfg.yaml: period_s is required"):
        load("mode: sim\n")
    with raises("<config>: inner is required"):
        from_mapping(Outer, {})
    with raises("o.yaml: inner.x is required"):
        load_yaml_text(Outer, "inner: {}\n", source="o.yaml")


def test_unknown_key_lists_known_keys_and_suggests() -> None:
    with raises(
        "cfg.yaml: split.eps_bq: unknown key; known keys here: eps_bw, eps_th, order;"
        " did you mean eps_bw?"
    ):
        load("period_s: 1\nsplit: {eps_bq: 1}\n")
    with raises(
        "cfg.yaml: zzz: unknown key; known keys here: period_s, mode, cycles,"
        " controller, split, observer"
    ):
        load("period_s: 1\nzzz: 1\n")
    with raises(
        "cfg.yaml: derived: unknown key; known keys here: period_s, mode, cycles,"
        " controller, split, observer"
    ):
        load("period_s: 1\nderived: 1\n")  # init=False fields are not configurable
    with pytest.raises(ConfigError, match=r"^cfg\.yaml: controller\.gains\.1: unknown key"):
        load("period_s: 1\ncontroller: {gains: {1: 2}}\n")


def test_from_mapping_path_prefixes_messages() -> None:
    with raises("x.yaml: drive.split.eps_bw must be ≥ 0 N·m, got -1.0"):
        from_mapping(Split, {"eps_bw": -1}, source="x.yaml", path="drive.split")


def test_section_must_be_a_mapping() -> None:
    with raises(
        "cfg.yaml: split: expected a section (a mapping of eps_bw, eps_th, order), got 3 (int)"
    ):
        load("period_s: 1\nsplit: 3\n")
    with raises("cfg.yaml: top level: expected a mapping of keys, got [1, 2] (list)"):
        load("[1, 2]\n")
    with raises("cfg.yaml: top level: expected a mapping of keys, got 'hello' (str)"):
        load("hello\n")


# --- scalar types -------------------------------------------------------------------------


def test_float_message_names_source_path_value_and_type() -> None:
    with raises("cfg.yaml: controller.gains.kp: expected a number, got 'abc' (str)"):
        load("period_s: 1\ncontroller: {gains: {kp: abc}}\n")


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("1e3", 1000.0),  # PyYAML 1.1 reads this as a *string*: accepted anyway
        ("1.0e3", 1000.0),
        ("'2.5'", 2.5),
        ("-1E-3", -0.001),
        ("7", 7.0),
        ("0x10", 16.0),
    ],
)
def test_float_accepts_numbers_and_numeric_strings(text: str, value: float) -> None:
    got = load(f"period_s: {text}\n").period_s
    assert got == value and type(got) is float


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        (".nan", "nan (float)"),
        (".NaN", "nan (float)"),
        ("nan", "'nan' (str)"),
        (".inf", "inf (float)"),
        ("-.inf", "-inf (float)"),
        ("inf", "'inf' (str)"),
        ("'-Infinity'", "'-Infinity' (str)"),
        ("1e999", "'1e999' (str)"),
    ],
)
def test_float_rejects_nan_and_inf(text: str, shown: str) -> None:
    with raises(f"cfg.yaml: period_s: expected a finite number, got {shown}"):
        load(f"period_s: {text}\n")


def test_float_rejects_huge_int_bool_and_containers() -> None:
    with pytest.raises(ConfigError, match=r"^cfg\.yaml: period_s: expected a finite number"):
        load(f"period_s: {10**400}\n")
    with raises("cfg.yaml: period_s: expected a number, got True (bool)"):
        load("period_s: true\n")
    with raises("cfg.yaml: period_s: expected a number, got [1] (list)"):
        load("period_s: [1]\n")
    with raises("cfg.yaml: period_s: expected a number, got None (NoneType)"):
        load("period_s:\n")


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        ("true", "True (bool)"),
        ("5.0", "5.0 (float)"),
        ("2.5", "2.5 (float)"),
        ("'3'", "'3' (str)"),
        ("1e3", "'1e3' (str)"),
    ],
)
def test_int_is_strict(text: str, shown: str) -> None:
    with raises(f"cfg.yaml: cycles: expected an integer, got {shown}"):
        load(f"period_s: 1\ncycles: {text}\n")


def test_int_accepts_yaml_integers() -> None:
    assert load("period_s: 1\ncycles: 1_000\n").cycles == 1000
    assert load("period_s: 1\ncycles: -3\n").cycles == -3


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("true", True),
        ("False", False),
        ("yes", True),
        ("NO", False),
        ("on", True),
        ("off", False),
    ],
)
def test_bool_accepts_yaml_bools(text: str, value: bool) -> None:
    assert load(f"period_s: 1\ncontroller: {{enabled: {text}}}\n").controller.enabled is value


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        ("1", "1 (int)"),
        ("0", "0 (int)"),
        ("'true'", "'true' (str)"),
        ("1.0", "1.0 (float)"),
    ],
)
def test_bool_rejects_non_bools_in_files(text: str, shown: str) -> None:
    with raises(f"cfg.yaml: controller.enabled: expected true or false, got {shown}"):
        load(f"period_s: 1\ncontroller: {{enabled: {text}}}\n")


def test_str_is_strict_in_files() -> None:
    with raises("cfg.yaml: controller.name: expected a string, got 12 (int)"):
        load("period_s: 1\ncontroller: {name: 12}\n")


def test_literal_lists_choices_and_suggests() -> None:
    with raises(
        "cfg.yaml: controller.kind: expected one of 'pid', 'cascade', got 'cascde'"
        " (str); did you mean 'cascade'?"
    ):
        load("period_s: 1\ncontroller: {kind: cascde}\n")
    with raises("cfg.yaml: mode: expected one of 'sim', 'real', got 1 (int)"):
        load("period_s: 1\nmode: 1\n")
    # Unquoted `on` is YAML's True: in a file the user must quote it, and is told the choices.
    with raises("cfg.yaml: controller.hold: expected one of 'on', 'off', 'auto', got True (bool)"):
        load("period_s: 1\ncontroller: {hold: on}\n")


def test_tuples() -> None:
    with raises("cfg.yaml: controller.schedule[1]: expected a number, got 'x' (str)"):
        load("period_s: 1\ncontroller: {schedule: [1, x]}\n")
    with raises("cfg.yaml: controller.window: expected a list of 2 items, got 3"):
        load("period_s: 1\ncontroller: {window: [0, 1, 2]}\n")
    with raises("cfg.yaml: controller.schedule: expected a list, got 3 (int)"):
        load("period_s: 1\ncontroller: {schedule: 3}\n")
    with raises("cfg.yaml: controller.schedule: expected a list, got '1,2' (str)"):
        load("period_s: 1\ncontroller: {schedule: '1,2'}\n")
    with raises("cfg.yaml: controller.taps[0]: expected an integer, got True (bool)"):
        load("period_s: 1\ncontroller: {taps: [true]}\n")
    with raises("cfg.yaml: controller.schedule[0]: expected a finite number, got nan (float)"):
        load("period_s: 1\ncontroller: {schedule: [.nan]}\n")
    assert load("period_s: 1\ncontroller: {schedule: []}\n").controller.schedule == ()


def test_optional() -> None:
    assert load("period_s: 1\ncontroller: {limit_nm: null}\n").controller.limit_nm is None
    assert load("period_s: 1\ncontroller: {limit_nm: 2}\n").controller.limit_nm == 2.0
    assert load("period_s: 1\nobserver: ~\n").observer is None
    with raises("cfg.yaml: controller.limit_nm: expected a number, got 'x' (str)"):
        load("period_s: 1\ncontroller: {limit_nm: x}\n")


# --- __post_init__ messages -----------------------------------------------------------------


def test_post_init_message_gets_full_dotted_path() -> None:
    with raises("cfg.yaml: split.eps_bw must be ≥ 0 N·m, got -1.0"):
        load("period_s: 1\nsplit: {eps_bw: -1}\n")
    with raises("cfg.yaml: split.eps_th must be ≥ eps_bw = 0.1, got 0.0"):
        load("period_s: 1\nsplit: {eps_th: 0}\n")
    with raises("cfg.yaml: controller.window must be increasing, got (1.0, 0.0)"):
        load("period_s: 1\ncontroller: {window: [1, 0]}\n")  # ValueError -> ConfigError


def test_post_init_message_without_field_name_gets_section_path() -> None:
    with raises("cfg.yaml: controller: a cascade needs a non-empty schedule"):
        load("period_s: 1\ncontroller: {kind: cascade, schedule: []}\n")  # TypeError too
    with raises("cfg.yaml: split: orders above 8 overflow the filter, got 9"):
        load("period_s: 1\nsplit: {order: 9}\n")  # 'orders' is not the field 'order'
    with raises("<config>: eps_bw must be ≥ 0 N·m, got -1.0"):
        from_mapping(Split, {"eps_bw": -1})  # top level: no path to prepend


def test_post_init_error_keeps_cause() -> None:
    with pytest.raises(ConfigError) as info:
        load("period_s: 1\ncontroller: {window: [1, 0]}\n")
    assert isinstance(info.value.__cause__, ValueError)


# --- YAML parsing ---------------------------------------------------------------------------


def test_malformed_yaml_names_line_and_column() -> None:
    with raises("cfg.yaml: line 3, column 9: invalid YAML: mapping values are not allowed here"):
        load("period_s: 1\nsplit:\n  eps: a: b\n")
    with raises(
        "cfg.yaml: line 2, column 2: invalid YAML: while parsing a flow sequence at"
        " line 1, column 4; expected ',' or ']', but got ':'"
    ):
        load("x: [1, 2\ny: 3\n")


def test_duplicate_keys_are_refused() -> None:
    with raises(
        "cfg.yaml: line 3, column 1: invalid YAML: duplicate key 'period_s' (first at line 1)"
    ):
        load("period_s: 1\nmode: sim\nperiod_s: 2\n")
    with raises("cfg.yaml: line 4, column 3: invalid YAML: duplicate key 'kp' (first at line 3)"):
        load("period_s: 1\ncontroller:\n  gains: {kp: 1,\n  kp: 2}\n")


def test_yaml_merge_keys_may_be_overridden() -> None:
    cfg = load("period_s: 1\ncontroller:\n  gains:\n    <<: {kp: 1, ki: 2}\n    kp: 3\n")
    assert cfg.controller.gains == Gains(3.0, 2.0)


def test_multiple_documents_and_unsafe_tags_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"^cfg\.yaml: line 2, column 1: invalid YAML: "):
        load("period_s: 1\n---\nperiod_s: 2\n")
    with pytest.raises(ConfigError, match=r"^cfg\.yaml: line 1, column 11: invalid YAML: "):
        load("period_s: !!python/object/apply:os.getcwd []\n")


def test_load_yaml_file(tmp_path: Path) -> None:
    path = tmp_path / "sim.yaml"
    path.write_text("period_s: 0.002\nsplit: {eps_bw: -1}\n", encoding="utf-8")
    with raises(f"{path}: split.eps_bw must be ≥ 0 N·m, got -1.0"):
        load_yaml(Root, path)
    path.write_text("period_s: 0.002\n", encoding="utf-8")
    assert load_yaml(Root, str(path)) == Root(period_s=0.002)
    (tmp_path / "empty.yaml").write_text("")
    assert load_yaml(Split, tmp_path / "empty.yaml") == Split()


def test_load_yaml_unreadable(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with raises(f"{missing}: no such configuration file"):
        load_yaml(Root, missing)
    with pytest.raises(ConfigError, match=f"^{re.escape(str(tmp_path))}: cannot read"):
        load_yaml(Root, tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"period_s: \xff\n")
    with pytest.raises(ConfigError, match=f"^{re.escape(str(bad))}: cannot read"):
        load_yaml(Root, bad)


# --- to_mapping -----------------------------------------------------------------------------


def test_to_mapping_is_plain_and_round_trips() -> None:
    cfg = load("period_s: 1\ncontroller: {taps: [3], limit_nm: 2}\nobserver: {gain: 2}\n")
    plain = to_mapping(cfg)
    assert plain["controller"]["schedule"] == [1.0, 2.0]
    assert plain["controller"]["gains"] == {"kp": 1.0, "ki": 0.0}
    assert "derived" not in plain
    assert json.loads(json.dumps(plain)) == plain
    assert from_mapping(Root, plain) == cfg
    assert load_yaml_text(Root, yaml.safe_dump(plain), source="dump") == cfg
    with pytest.raises(TypeError):
        to_mapping({"not": "a dataclass"})


finite = st.floats(allow_nan=False, allow_infinity=False)
names = st.text(alphabet="abcxyz019 _-:#'\"yesno", max_size=8)


@st.composite
def roots(draw: st.DrawFn) -> Root:
    lo, hi = sorted(draw(st.lists(finite, min_size=2, max_size=2, unique=True)))
    eps_bw = draw(st.floats(0.0, 1e6))
    controller = Controller(
        kind=draw(st.sampled_from(["pid", "cascade"])),
        hold=draw(st.sampled_from(["on", "off", "auto"])),
        gains=Gains(draw(finite), draw(finite)),
        schedule=tuple(draw(st.lists(finite, min_size=1, max_size=4))),
        window=(lo, hi),
        taps=tuple(draw(st.lists(st.integers(-(2**70), 2**70), max_size=3))),
        flags=tuple(draw(st.lists(st.booleans(), max_size=3))),
        limit_nm=draw(st.none() | finite),
        label=draw(st.none() | names),
        enabled=draw(st.booleans()),
        name=draw(names),
    )
    return Root(
        period_s=draw(finite),
        mode=draw(st.sampled_from(["sim", "real"])),
        cycles=draw(st.integers()),
        controller=controller,
        split=Split(eps_bw, eps_bw + draw(st.floats(0.0, 1e6)), draw(st.integers(-5, 8))),
        observer=draw(st.none() | st.builds(Observer, finite)),
    )


@settings(derandomize=True, max_examples=150, deadline=None)
@given(roots())
def test_round_trip_property(cfg: Root) -> None:
    plain = to_mapping(cfg)
    assert from_mapping(Root, plain) == cfg
    assert load_yaml_text(Root, yaml.safe_dump(plain), source="dump") == cfg


# --- apply_overrides ------------------------------------------------------------------------


def test_override_returns_new_validated_tree_and_leaves_original() -> None:
    new = apply_overrides(BASE, ["split.eps_bw=0.3", "controller.gains.kp=1e-3", "cycles=0"])
    assert new.split == Split(0.3, 0.5, 3)
    assert new.controller.gains.kp == 0.001 and new.cycles == 0
    assert Root(period_s=0.001) == BASE  # untouched
    assert new.observer is BASE.observer
    with pytest.raises(dataclasses.FrozenInstanceError):
        new.split.eps_bw = 1.0  # type: ignore[misc]
    assert apply_overrides(BASE, []) == BASE


def test_override_untouched_sections_are_shared() -> None:
    new = apply_overrides(BASE, ["controller.name=x"])
    assert new.split is BASE.split and new.controller.gains is BASE.controller.gains


def test_overrides_are_validated_together() -> None:
    # Each alone breaks eps_th >= eps_bw (or would be checked against the old value); together fine.
    new = apply_overrides(BASE, ["split.eps_bw=5", "split.eps_th=6"])
    assert new.split == Split(5.0, 6.0, 3)
    assert apply_overrides(BASE, ["cycles=1", "cycles=2"]).cycles == 2  # last one wins


@pytest.mark.parametrize(
    ("item", "path", "value"),
    [
        ("period_s=0", "period_s", 0.0),
        ("period_s= 1e-3 ", "period_s", 0.001),
        ("controller.schedule=[0, 1]", "controller.schedule", (0.0, 1.0)),
        ("controller.schedule=1,2,3", "controller.schedule", (1.0, 2.0, 3.0)),
        ("controller.schedule=1e3, 2", "controller.schedule", (1000.0, 2.0)),
        ("controller.schedule=4", "controller.schedule", (4.0,)),
        ("controller.schedule=[]", "controller.schedule", ()),
        ("controller.window=-1,1", "controller.window", (-1.0, 1.0)),
        ("controller.taps=1,2", "controller.taps", (1, 2)),
        ("controller.flags=1,off,YES", "controller.flags", (True, False, True)),
        ("controller.kind=cascade", "controller.kind", "cascade"),
        ("controller.hold=on", "controller.hold", "on"),
        ("controller.hold=off", "controller.hold", "off"),
        ("controller.limit_nm=null", "controller.limit_nm", None),
        ("controller.limit_nm=None", "controller.limit_nm", None),
        ("controller.limit_nm=~", "controller.limit_nm", None),
        ("controller.limit_nm=2.5", "controller.limit_nm", 2.5),
        ("controller.label=none", "controller.label", "none"),  # str | None: 'none' is text
        ("controller.label=null", "controller.label", None),
        ("controller.name=123", "controller.name", "123"),
        ("controller.name=yes", "controller.name", "yes"),
        ("controller.name='quoted text'", "controller.name", "quoted text"),
        ("controller.name=a=b", "controller.name", "a=b"),
        ("observer={gain: 3}", "observer", Observer(3.0)),
        ("mode=real", "mode", "real"),
    ]
    + [
        (f"controller.enabled={w}", "controller.enabled", v)
        for w, v in [
            ("true", True),
            ("FALSE", False),
            ("Yes", True),
            ("no", False),
            ("On", True),
            ("OFF", False),
            ("1", True),
            ("0", False),
        ]
    ],
)
def test_override_values(item: str, path: str, value: object) -> None:
    got = get_path(apply_overrides(BASE, [item]), path)
    assert got == value and type(got) is type(value)


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("split", "--set: 'split': expected dotted.path=value, e.g. section.key=1.5"),
        ("=3", "--set: '=3': expected dotted.path=value, e.g. section.key=1.5"),
        (
            "splt.eps_bw=1",
            "--set: splt: unknown key; known keys here: period_s, mode, cycles,"
            " controller, split, observer; did you mean split?",
        ),
        (
            "split.eps_bq=1",
            "--set: split.eps_bq: unknown key; known keys here: eps_bw, eps_th,"
            " order; did you mean eps_bw?",
        ),
        (
            "controller.gainz.kp=1",
            "--set: controller.gainz: unknown key; known keys here: kind,"
            " hold, gains, schedule, window, taps, flags, limit_nm, label,"
            " enabled, name; did you mean gains?",
        ),
        (
            "split=1",
            "--set: split is a section; set one of its keys: split.eps_bw, split.eps_th,"
            " split.order",
        ),
        (
            "controller.gains=1",
            "--set: controller.gains is a section; set one of its keys:"
            " controller.gains.kp, controller.gains.ki",
        ),
        ("cycles.x=1", "--set: cycles.x: cycles is not a section, it has no key 'x'"),
        (
            "observer.gain=3",
            "--set: observer.gain: observer is not a section, it has no key 'gain'",
        ),
        ("controller.gains.kp=abc", "--set: controller.gains.kp: expected a number, got 'abc'"),
        ("controller.gains.kp=", "--set: controller.gains.kp: expected a number, got ''"),
        ("controller.gains.kp=[1, 2", "--set: controller.gains.kp: expected a number, got '[1, 2'"),
        (
            "controller.gains.kp=nan",
            "--set: controller.gains.kp: expected a finite number, got 'nan'",
        ),
        (
            "controller.gains.kp=-.inf",
            "--set: controller.gains.kp: expected a finite number, got '-.inf'",
        ),
        ("controller.gains.kp=true", "--set: controller.gains.kp: expected a number, got 'true'"),
        ("cycles=2.0", "--set: cycles: expected an integer, got '2.0'"),
        ("cycles=yes", "--set: cycles: expected an integer, got 'yes'"),
        ("controller.enabled=2", "--set: controller.enabled: expected true or false, got '2'"),
        (
            "controller.kind=pidd",
            "--set: controller.kind: expected one of 'pid', 'cascade',"
            " got 'pidd'; did you mean 'pid'?",
        ),
        ("controller.window=1,2,3", "--set: controller.window: expected a list of 2 items, got 3"),
        ("controller.schedule=1,x", "--set: controller.schedule[1]: expected a number, got 'x'"),
        (
            "controller.schedule=[1, x]",
            "--set: controller.schedule[1]: expected a number, got 'x' (str)",
        ),
        ("split.eps_bw=-1", "--set: split.eps_bw must be ≥ 0 N·m, got -1.0"),
        ("split.order=9", "--set: split: orders above 8 overflow the filter, got 9"),
        ("controller.window=1,0", "--set: controller.window must be increasing, got (1.0, 0.0)"),
        ("controller.kind=cascade", None),  # valid alone (schedule defaults non-empty)
    ],
)
def test_override_errors(item: str, message: str | None) -> None:
    if message is None:
        apply_overrides(BASE, [item])
        return
    with raises(message):
        apply_overrides(BASE, [item])


def test_override_cross_field_error_in_section() -> None:
    with raises("--set: controller: a cascade needs a non-empty schedule"):
        apply_overrides(BASE, ["controller.kind=cascade", "controller.schedule=[]"])


def test_override_custom_source_and_optional_section() -> None:
    with raises("dmcd.toml: split.eps_th must be ≥ eps_bw = 0.1, got 0.0"):
        apply_overrides(BASE, ["split.eps_th=0"], source="dmcd.toml")
    with_obs = apply_overrides(BASE, ["observer={gain: 2}"])
    assert apply_overrides(with_obs, ["observer.gain=5"]).observer == Observer(5.0)
    assert apply_overrides(with_obs, ["observer=null"]).observer is None
    assert apply_overrides(with_obs, ["observer.gain=5", "observer=null"]).observer is None
    assert apply_overrides(with_obs, ["observer=null", "observer.gain=5"]).observer == Observer(5)


def test_override_rejects_non_dataclass() -> None:
    with pytest.raises(TypeError):
        apply_overrides({"a": 1}, ["a=2"])


# --- get_path / known_paths -----------------------------------------------------------------


def test_get_path() -> None:
    assert get_path(BASE, "controller.gains.kp") == 1.0
    assert get_path(BASE, "split") is BASE.split
    assert get_path(BASE, "") is BASE
    assert get_path(BASE, "derived") == 0.0  # readable even though not configurable
    with raises(
        "split.eps_bq: unknown key; known keys here: eps_bw, eps_th, order; did you mean eps_bw?"
    ):
        get_path(BASE, "split.eps_bq")
    with raises("cycles.x: cycles is not a section"):
        get_path(BASE, "cycles.x")


def test_known_paths() -> None:
    assert known_paths(Root) == [
        "period_s",
        "mode",
        "cycles",
        "controller.kind",
        "controller.hold",
        "controller.gains.kp",
        "controller.gains.ki",
        "controller.schedule",
        "controller.window",
        "controller.taps",
        "controller.flags",
        "controller.limit_nm",
        "controller.label",
        "controller.enabled",
        "controller.name",
        "split.eps_bw",
        "split.eps_th",
        "split.order",
        "observer.gain",
    ]
    for path in known_paths(Root):
        get_path(apply_overrides(BASE, ["observer={}"]), path)
    with pytest.raises(TypeError):
        known_paths(int)


def test_non_dataclass_type_is_a_programming_error() -> None:
    with pytest.raises(TypeError):
        from_mapping(dict, {})
