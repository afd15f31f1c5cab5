"""Configurations: the YAML loader, merging a user configuration into defaults with type checks, and
the one ``KEY=VALUE`` override syntax of every command line option.

No imports of other cyclecorr modules (layer 0, docs/architecture.md).
"""

from __future__ import annotations

import copy
import difflib
import re
from collections.abc import Mapping
from typing import IO, Any

import yaml


class ConfigKeyError(KeyError):
    """An unknown configuration key; ``str()`` is the plain message (``KeyError`` would quote it)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ConfigValueError(ValueError):
    """A configuration value of the wrong type or out of range; ``key`` is its dotted name."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


class ConfigLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that reads YAML 1.2 floats: ``3e-4`` and ``1E5`` are floats, not strings.

    PyYAML follows YAML 1.1, whose float pattern needs a dot (``3.0e-4``), so ``lr: 3e-4`` would be
    the string ``"3e-4"`` and a run would fail much later. Used for every config file and override.
    """


# Replace (not add to) the float resolvers: the first matching resolver wins.
ConfigLoader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:float"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |[-+]?\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+\.[0-9_]*
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _refuse_aliases(self: yaml.SafeLoader, parent: Any, index: Any) -> Any:
    """``Composer.compose_node`` refusing aliases: a config never needs them, and nested aliases
    (the "billion laughs") would expand to a document too large to build."""
    if self.check_event(yaml.events.AliasEvent):
        event = self.peek_event()
        raise yaml.composer.ComposerError(
            None, None, f"YAML aliases (*{event.anchor}) are not allowed in cyclecorr configs: write the value out",
            event.start_mark)
    return yaml.SafeLoader.compose_node(self, parent, index)


def _unique_keys(self: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    """``construct_mapping`` refusing a key given twice (PyYAML keeps the last one silently)."""
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = self.construct_object(key_node, deep=True)
        try:
            duplicate = key in seen
            seen.add(key)
        except TypeError:  # an unhashable key: construct_mapping names it
            continue
        if duplicate:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (each key may appear once in a mapping)", key_node.start_mark)
    return yaml.SafeLoader.construct_mapping(self, node, deep=deep)


ConfigLoader.compose_node = _refuse_aliases  # type: ignore[method-assign]
ConfigLoader.construct_mapping = _unique_keys  # type: ignore[method-assign]


def load_yaml(text: str | IO[str], source: str) -> Any:
    """Parse YAML with :class:`ConfigLoader`; malformed input is a ``ValueError`` naming ``source``,
    the line and column and what is wrong (no parser traceback). A key given twice in a mapping and
    aliases (``*name``) are errors too."""
    try:
        return yaml.load(text, Loader=ConfigLoader)  # noqa: S506 - ConfigLoader is a SafeLoader
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None) or getattr(err, "context_mark", None)
        where = f"{source}, line {mark.line + 1}, column {mark.column + 1}" if mark is not None else source
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        context = getattr(err, "context", None)
        detail = f"{problem} ({context})" if context else problem
        raise ValueError(f"{where}: malformed YAML: {detail}") from None

def _type_names(types: tuple[type, ...]) -> str:
    names = {type(None): "null", bool: "bool", int: "int", float: "float", str: "string",
             list: "list", tuple: "list", dict: "mapping"}
    out: list[str] = []
    for t in types:
        name = names.get(t, t.__name__)
        if name not in out:
            out.append(name)
    return " or ".join(out)


def _is_instance(value: Any, types: tuple[type, ...]) -> bool:
    """``isinstance`` where bools are not ints, ints count as floats and lists as tuples."""
    for t in types:
        if t is type(None) and value is None:
            return True
        if t is bool and isinstance(value, bool):
            return True
        if t is int and isinstance(value, int) and not isinstance(value, bool):
            return True
        if t is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return True
        if t in (list, tuple) and isinstance(value, (list, tuple)):
            return True
        if t in (dict, Mapping) and isinstance(value, Mapping):
            return True
        if t is str and isinstance(value, str):
            return True
        if t not in (type(None), bool, int, float, list, tuple, dict, Mapping, str) and isinstance(value, t):
            return True
    return False


def _check_value(key: str, default: Any, value: Any, types: Mapping[str, tuple[type, ...]]) -> Any:
    """``value`` checked against the type of ``default`` (or ``types[key]``); ints become floats
    where a float is expected. Raises ``ValueError`` naming the key, the value and the type."""
    if key in types:
        allowed = tuple(types[key])
    elif default is None:
        return copy.deepcopy(value)  # no default type: anything goes (the consumer checks)
    elif isinstance(default, Mapping):
        allowed = (dict,)
    elif isinstance(default, (list, tuple)):
        allowed = (list,)
    else:
        allowed = (type(default),)
    if not _is_instance(value, allowed):
        if isinstance(value, Mapping) and dict not in allowed:
            raise ConfigValueError(
                f"config {key}: expected {_type_names(allowed)}, got a mapping {dict(value)!r}; "
                f"{key} is a value, not a section with sub-keys", key
            )
        got = "a mapping" if isinstance(value, Mapping) else "null" if value is None else type(value).__name__
        raise ConfigValueError(f"config {key}: expected {_type_names(allowed)}, got {value!r} ({got})", key)
    if isinstance(value, (list, tuple)) and isinstance(default, (list, tuple)) and default and key not in types:
        # lists of numbers (sizes, ranges): each element like the default's elements
        kinds = {type(v) for v in default}
        if len(kinds) == 1 and next(iter(kinds)) in (int, float, str, bool):
            kind = next(iter(kinds))
            for i, item in enumerate(value):
                if not _is_instance(item, (kind,)):
                    raise ConfigValueError(
                        f"config {key}: expected a list of {_type_names((kind,))}, got {list(value)!r} "
                        f"(item {i}: {item!r})", key
                    )
            if kind is float:
                value = [float(v) for v in value]
        return list(value) if isinstance(default, list) or isinstance(value, list) else copy.deepcopy(value)
    if float in allowed and isinstance(value, int) and not isinstance(value, bool) and int not in allowed:
        return float(value)
    return copy.deepcopy(value)


def merge_conf(
    default: Mapping[str, Any],
    conf: Mapping[str, Any] | None,
    check_types: bool = False,
    types: Mapping[str, tuple[type, ...]] | None = None,
    prefix: str = "",
) -> dict[str, Any]:
    """Merge a user configuration into a default one (recursively), rejecting unknown keys.

    Unknown keys are an error rather than silently ignored, so a typo in a config file or on the
    command line never goes unnoticed; the message names close matches.

    Args:
        check_types: check every given value against the type of its default (``ValueError``
            naming the key, the value and the expected type). Ints are accepted (as floats) where
            floats are expected, bools are not ints, keys whose default is ``None`` take anything.
        types: dotted key -> allowed types, for keys that legitimately take several
            (``type(None)`` for null).
        prefix: dotted path of ``default`` inside the whole configuration (for messages).
    """
    out = copy.deepcopy(dict(default))
    if conf is not None and not isinstance(conf, Mapping):
        where = f"config {prefix[:-1]}" if prefix else "config"
        raise ConfigValueError(f"{where}: expected a mapping, got {conf!r} ({type(conf).__name__})", prefix[:-1] or None)
    for key, value in (conf or {}).items():
        full = f"{prefix}{key}"
        if key not in out:
            close = difflib.get_close_matches(str(key), [str(k) for k in out], n=3, cutoff=0.6)
            hint = f" (did you mean {' or '.join(repr(prefix + c) for c in close)}?)" if close else ""
            raise ConfigKeyError(f"unknown configuration key {full!r}{hint}; known keys: {sorted(out)}")
        if isinstance(out[key], Mapping) and isinstance(value, Mapping):
            out[key] = merge_conf(out[key], value, check_types, types, prefix=f"{full}.")
        elif check_types:
            out[key] = _check_value(full, out[key], value, types or {})
        else:
            out[key] = copy.deepcopy(value)
    return out


def nested(key: str, value: Any) -> dict[str, Any]:
    """``nested("a.b", 3)`` -> ``{"a": {"b": 3}}``."""
    parts = key.strip().split(".")
    if not all(p.strip() for p in parts):
        raise ValueError(f"config key {key!r}: expected dotted names like loss.quantile")
    *parents, last = (p.strip() for p in parts)
    out: dict[str, Any] = {last: value}
    for part in reversed(parents):
        out = {part: out}
    return out


def parse_key_value(item: str, option: str = "--set") -> tuple[str, Any]:
    """``"a.b=3"`` -> ``("a.b", 3)``: the one ``KEY=VALUE`` syntax of every command line option.

    The value is parsed by :func:`load_yaml` (the config loader: ``16``, ``3e-4``, ``true``,
    ``[96, 128]``, ``null``; an empty value is ``null``; quote to keep a string: ``'x="1:2"'``).
    ``ValueError`` (one line naming ``option`` and the item) when there is no ``=``, no key, or the
    value is malformed YAML.
    """
    if "=" not in item:
        raise ValueError(f"{option} {item!r} must look like key.sub=value")
    key, value = item.split("=", 1)
    key = key.strip()
    if not key:
        raise ValueError(f"{option} {item!r}: no key before '='")
    return key, load_yaml(value, f"{option} {item}")


def parse_override(item: str, option: str = "--set") -> dict[str, Any]:
    """``"a.b=3"`` -> ``{"a": {"b": 3}}``; values are parsed as YAML (:func:`parse_key_value`)."""
    return nested(*parse_key_value(item, option))
