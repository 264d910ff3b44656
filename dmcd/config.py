"""YAML -> tree of frozen dataclasses, validated at the boundary, with dotted ``--set`` overrides.

The loader knows no section by name: it walks any dataclass tree through
``typing.get_type_hints`` and ``dataclasses.fields``, so a new section needs no code here.
Every error is a :class:`ConfigError` reading ``"{source}: {dotted.path}: {reason}"``, so
the user sees the file (or ``--set``) and the exact key to fix before anything runs.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import types
from collections.abc import Hashable, Mapping, Sequence
from typing import Any, Literal, TypeVar, Union, cast, get_args, get_origin, get_type_hints

import yaml

from dmcd.errors import ConfigError

T = TypeVar("T")

_BOOL_WORDS = {
    "true": True,
    "yes": True,
    "on": True,
    "1": True,
    "false": False,
    "no": False,
    "off": False,
    "0": False,
}


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys: PyYAML silently keeps the last one,
    which hides a typo'd copy-paste in a config file."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Hashable, Any]:
        seen: dict[Any, yaml.Mark] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # '<<: *base' then overriding a key is legitimate
            key = self.construct_object(key_node, deep=False)
            if not isinstance(key, Hashable):
                continue  # the base class reports unhashable keys
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f"duplicate key {key!r} (first at line {seen[key].line + 1})",
                    key_node.start_mark,
                )
            seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


class _Edits(dict[str, Any]):
    """Pending --set changes inside one section (distinguishes 'descend' from a leaf value)."""


def _fail(source: str, path: str, reason: str) -> ConfigError:
    return ConfigError(": ".join(part for part in (source, path, reason) if part))


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _show(value: Any, raw: str | None = None) -> str:
    """The offending value as the user wrote it: the --set text, or the YAML value and type."""
    if raw is not None:
        return repr(raw.strip())
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _is_section(obj: Any) -> bool:
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type)


def _require_dataclass(cls: Any) -> type[Any]:
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"dmcd.config works on dataclass types, got {cls!r}")
    return cls


def _hints(cls: type[Any]) -> dict[str, Any]:
    """Resolved annotations (modules use ``from __future__ import annotations``); load time only."""
    return get_type_hints(cls)


def _keys(cls: type[Any]) -> list[str]:
    """The keys a section accepts: its init fields, in declaration order."""
    return [f.name for f in dataclasses.fields(cls) if f.init]


def _unknown(source: str, path: str, name: str, known: list[str]) -> ConfigError:
    reason = f"unknown key; known keys here: {', '.join(known)}"
    close = difflib.get_close_matches(name, known, n=1)
    return _fail(source, path, reason + (f"; did you mean {close[0]}?" if close else ""))


def _section_type(tp: Any) -> type[Any] | None:
    """The dataclass a field holds (also through ``X | None``), else None for a leaf."""
    if get_origin(tp) in (Union, types.UnionType):
        arms = [a for a in get_args(tp) if a is not type(None)]
        tp = arms[0] if len(arms) == 1 else None
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


def _construct(cls: type[Any], source: str, path: str, build: Any, *args: Any, **kw: Any) -> Any:
    """Build a section, turning its ``__post_init__`` complaint into a dotted-path ConfigError.

    A message that starts with one of the section's field names gets the section path
    glued on ("split.eps_bw must be ≥ 0"), so the user sees the full key to fix.
    """
    try:
        return build(*args, **kw)
    except (ConfigError, ValueError, TypeError) as exc:
        msg = str(exc) or type(exc).__name__
        for name in sorted((f.name for f in dataclasses.fields(cls)), key=len, reverse=True):
            rest = msg[len(name) : len(name) + 1]
            if msg.startswith(name) and not (rest.isalnum() or rest == "_"):
                raise ConfigError(": ".join(p for p in (source, _join(path, msg)) if p)) from exc
        raise _fail(source, path, msg) from exc


def from_mapping(
    cls: type[T], data: Mapping[str, Any] | None, *, source: str = "<config>", path: str = ""
) -> T:
    """Build ``cls`` from plain data (parsed YAML); missing keys take the dataclass default.

    ``path`` is the dotted location of this section, used in messages only.
    """
    klass = _require_dataclass(cls)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        where = "" if path else "top level: "
        raise _fail(source, path, f"{where}expected a mapping of keys, got {_show(data)}")
    known = _keys(klass)
    for key in data:
        if not isinstance(key, str) or key not in known:
            raise _unknown(source, _join(path, str(key)), str(key), known)
    hints, kwargs = _hints(klass), {}
    for f in dataclasses.fields(klass):
        if not f.init:
            continue
        where = _join(path, f.name)
        if f.name in data:
            kwargs[f.name] = _coerce(hints[f.name], data[f.name], source=source, path=where)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{source}: {where} is required")
    return cast(T, _construct(klass, source, path, klass, **kwargs))


def _coerce(tp: Any, value: Any, *, source: str, path: str, raw: str | None = None) -> Any:
    """Check and convert one value to the annotation ``tp``; ``raw`` is the --set text, if any."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        return _coerce_literal(get_args(tp), value, source=source, path=path, raw=raw)
    if origin in (Union, types.UnionType):
        return _coerce_union(get_args(tp), value, source=source, path=path, raw=raw)
    if origin is tuple:
        return _coerce_tuple(get_args(tp), value, source=source, path=path, raw=raw)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if value is not None and not isinstance(value, Mapping):
            raise _fail(
                source,
                path,
                f"expected a section (a mapping of {', '.join(_keys(tp))}),"
                f" got {_show(value, raw)}",
            )
        return from_mapping(tp, value, source=source, path=path)  # None: all defaults
    if tp is bool:
        if raw is not None and raw.strip().lower() in _BOOL_WORDS:
            return _BOOL_WORDS[raw.strip().lower()]
        if isinstance(value, bool):
            return value
        raise _fail(source, path, f"expected true or false, got {_show(value, raw)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return int(value)
        raise _fail(source, path, f"expected an integer, got {_show(value, raw)}")
    if tp is float:
        return _coerce_float(value, source=source, path=path, raw=raw)
    if tp is str:
        if isinstance(value, str):
            return value
        if raw is not None:
            return raw.strip()  # --set name=123 means the text "123"
        raise _fail(source, path, f"expected a string, got {_show(value)}")
    raise TypeError(f"dmcd.config cannot load {path} of type {tp!r}")


def _coerce_float(value: Any, *, source: str, path: str, raw: str | None) -> float:
    """Numbers and numeric strings (PyYAML reads ``1e3`` as a string); never bool, NaN or ±inf."""
    number: float | None = None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
    elif isinstance(value, str):
        try:
            number = float(value.strip())
        except ValueError:
            number = None
    if number is None:
        raise _fail(source, path, f"expected a number, got {_show(value, raw)}")
    if not math.isfinite(number):
        raise _fail(source, path, f"expected a finite number, got {_show(value, raw)}")
    return number


def _coerce_literal(
    choices: tuple[Any, ...], value: Any, *, source: str, path: str, raw: str | None
) -> Any:
    for choice in choices:  # type-exact: True is not the choice 1
        if type(choice) is type(value) and choice == value:
            return choice
    if raw is not None and raw.strip() in choices:
        return raw.strip()  # --set mode=on is the text 'on', not YAML's True
    reason = f"expected one of {', '.join(repr(c) for c in choices)}, got {_show(value, raw)}"
    close = difflib.get_close_matches(str(value), [c for c in choices if isinstance(c, str)], 1)
    raise _fail(source, path, reason + (f"; did you mean {close[0]!r}?" if close else ""))


def _coerce_union(
    arms: tuple[Any, ...], value: Any, *, source: str, path: str, raw: str | None
) -> Any:
    real = [a for a in arms if a is not type(None)]
    if len(real) < len(arms):
        if value is None:
            return None
        if raw is not None and raw.strip().lower() == "none" and str not in real:
            return None
    if len(real) == 1:
        return _coerce(real[0], value, source=source, path=path, raw=raw)
    for arm in real:
        try:
            return _coerce(arm, value, source=source, path=path, raw=raw)
        except ConfigError:
            continue
    names = " or ".join(getattr(a, "__name__", repr(a)) for a in arms)
    raise _fail(source, path, f"expected {names}, got {_show(value, raw)}")


def _coerce_tuple(
    args: tuple[Any, ...], value: Any, *, source: str, path: str, raw: str | None
) -> tuple[Any, ...]:
    items: list[tuple[Any, str | None]]
    if isinstance(value, (list, tuple)):
        items = [(item, None) for item in value]
    elif raw is not None:  # --set gains=1,2,3 (or a single value)
        items = [(_parse_text(part), part) for part in raw.split(",")]
    else:
        raise _fail(source, path, f"expected a list, got {_show(value)}")
    variadic = len(args) == 2 and args[1] is Ellipsis
    if not variadic and len(items) != len(args):
        raise _fail(source, path, f"expected a list of {len(args)} items, got {len(items)}")
    types_ = [args[0]] * len(items) if variadic else list(args)
    return tuple(
        _coerce(tp, item, source=source, path=f"{path}[{i}]", raw=text)
        for i, (tp, (item, text)) in enumerate(zip(types_, items, strict=True))
    )


def to_mapping(obj: Any) -> dict[str, Any]:
    """Plain dicts/lists/scalars of a tree (to dump as YAML/JSON); from_mapping reads it back."""
    if not _is_section(obj):
        raise TypeError(f"to_mapping expects a dataclass instance, got {type(obj).__name__}")
    return cast(dict[str, Any], _plain(obj))


def _plain(value: Any) -> Any:
    if _is_section(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, (tuple, list)):
        return [_plain(item) for item in value]
    if isinstance(value, str):
        return str(value)  # a str subclass (schema.ByBus) as the plain str a dump can write
    if value is None or isinstance(value, (bool, int, float)):
        return value
    raise TypeError(f"to_mapping cannot represent {type(value).__name__} value {value!r}")


def load_yaml_text(cls: type[T], text: str, *, source: str) -> T:
    """Parse YAML text (safe loader, duplicate keys refused) into ``cls``; empty = defaults."""
    return from_mapping(cls, parse_yaml_text(text, source=source), source=source)


def parse_yaml_text(text: str, *, source: str) -> Any:
    """The plain data of YAML text (safe loader, duplicate keys refused); errors name the line."""
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass: safe
    except yaml.MarkedYAMLError as exc:
        mark, start = exc.problem_mark or exc.context_mark, exc.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        context = exc.context and (
            f"{exc.context} at line {start.line + 1}, column {start.column + 1}"
            if start
            else exc.context
        )
        reason = "; ".join(str(p) for p in (context, exc.problem) if p) or str(exc)
        raise _fail(source, where, f"invalid YAML: {reason}") from exc
    except yaml.YAMLError as exc:
        raise _fail(source, "", f"invalid YAML: {exc}") from exc
    return data


def load_yaml(cls: type[T], path: str | os.PathLike[str]) -> T:
    """Read a YAML file into ``cls``; messages name the file."""
    source = os.fspath(path)
    return load_yaml_text(cls, read_text(source), source=source)


def read_text(source: str) -> str:
    """A configuration file's text; a missing or unreadable file is a ConfigError naming it."""
    try:
        with open(source, encoding="utf-8") as stream:
            text = stream.read()
    except FileNotFoundError as exc:
        raise _fail(source, "", "no such configuration file") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise _fail(source, "", f"cannot read configuration file: {exc}") from exc
    return text


def _parse_text(text: str) -> Any:
    """A --set value as YAML ('0', '1e-3', '[0, 1]', 'null'); unparsable text stays text."""
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass: safe
    except yaml.YAMLError:
        return text


def apply_overrides(obj: T, overrides: Sequence[str], *, source: str = "--set") -> T:
    """Return a new tree with each ``dotted.path=value`` applied; ``obj`` is left as it was.

    All values are type-checked first, then every touched section is rebuilt once, bottom
    up, so cross-field checks see the final values (``--set lo=5 --set hi=10`` works
    even when the old ``hi`` was below 5).
    """
    if not _is_section(obj):
        raise TypeError(f"apply_overrides expects a dataclass instance, got {type(obj).__name__}")
    edits = _Edits()
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise _fail(source, repr(item), "expected dotted.path=value, e.g. section.key=1.5")
        parts = key.split(".")
        section: Any = obj
        node = edits
        for i, name in enumerate(parts[:-1]):
            here = ".".join(parts[: i + 1])
            if name not in _keys(type(section)):
                raise _unknown(source, here, name, _keys(type(section)))
            section = getattr(section, name)
            if not _is_section(section):
                raise _fail(source, key, f"{here} is not a section, it has no key {parts[i + 1]!r}")
            if not isinstance(node.get(name), _Edits):  # an earlier 'name=...': last one wins
                node[name] = _Edits()
            node = node[name]
        leaf = parts[-1]
        if leaf not in _keys(type(section)):
            raise _unknown(source, key, leaf, _keys(type(section)))
        current, hint = getattr(section, leaf), _hints(type(section))[leaf]
        if _is_section(current) and type(None) not in get_args(hint):  # X | None: may be nulled
            inner = ", ".join(_join(key, p) for p in known_paths(type(current)))
            raise ConfigError(f"{source}: {key} is a section; set one of its keys: {inner}")
        node[leaf] = _coerce(hint, _parse_text(text), source=source, path=key, raw=text)
    return cast(T, _rebuild(obj, edits, source, ""))


def _rebuild(obj: Any, edits: _Edits, source: str, path: str) -> Any:
    changes = {
        name: _rebuild(getattr(obj, name), edit, source, _join(path, name))
        if isinstance(edit, _Edits)
        else edit
        for name, edit in edits.items()
    }
    return _construct(type(obj), source, path, dataclasses.replace, obj, **changes)


def get_path(obj: Any, dotted: str) -> Any:
    """The value at ``dotted`` ('' is the tree itself); ConfigError names an unknown key."""
    current = obj
    parts = dotted.split(".") if dotted else []
    for i, name in enumerate(parts):
        here = ".".join(parts[: i + 1])
        if not _is_section(current):
            raise ConfigError(f"{here}: {'.'.join(parts[:i])} is not a section")
        names = [f.name for f in dataclasses.fields(current)]
        if name not in names:
            raise _unknown("", here, name, names)
        current = getattr(current, name)
    return current


def known_paths(cls: type) -> list[str]:
    """Every settable leaf as a dotted path, in declaration order (for help and errors)."""
    klass, hints, out = _require_dataclass(cls), _hints(_require_dataclass(cls)), []
    for name in _keys(klass):
        sub = _section_type(hints[name])
        out.extend([f"{name}.{p}" for p in known_paths(sub)] if sub is not None else [name])
    return out
