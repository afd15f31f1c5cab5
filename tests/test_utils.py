"""The shared configuration helpers: one ``KEY=VALUE`` syntax, one registry behaviour."""

from __future__ import annotations

import pytest

from cyclecorr.conf import nested, parse_key_value, parse_override


def test_parse_key_value_uses_the_config_yaml_loader():
    assert parse_key_value("optim.lr=3e-4") == ("optim.lr", 3e-4)
    assert parse_key_value(" data.size =[96, 128]") == ("data.size", [96, 128])
    assert parse_key_value("data.root=") == ("data.root", None)
    assert parse_key_value("a=x=y") == ("a", "x=y")
    assert parse_key_value('a="1:2"') == ("a", "1:2")
    assert parse_override("a.b.c=true") == {"a": {"b": {"c": True}}}
    assert nested("a.b", 3) == {"a": {"b": 3}}


@pytest.mark.parametrize(
    "item, message",
    [("a.b", "--opt 'a.b' must look like key.sub=value"), ("=3", "no key"),
     ("a=[1", "--opt a=[1, line 1, column 3: malformed YAML")],
)
def test_parse_key_value_errors_name_the_option(item, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        parse_key_value(item, "--opt")


def test_nested_rejects_empty_parts():
    with pytest.raises(ValueError, match="dotted names"):
        nested("a..b", 1)


def test_registry_register_get_list():
    from cyclecorr.names import Registry, UnknownNameError

    reg = Registry("widget", hint="(or a path)")
    assert reg.register("b", 2) == 2

    @reg.register("a")
    def make():
        return 1

    assert reg.get("a") is make and reg["b"] == 2 and "a" in reg and list(reg) == ["b", "a"] and len(reg) == 2
    assert reg.list() == ["a", "b"] and dict(reg.items()) == {"a": make, "b": 2}
    with pytest.raises(ValueError, match="widget 'a' is already registered"):
        reg.register("a", 3)
    assert reg.get("a") is make  # not overwritten
    with pytest.raises(UnknownNameError, match=r"unknown widget 'c'; registered: a, b \(or a path\)") as info:
        reg.get("c")
    assert isinstance(info.value, KeyError) and isinstance(info.value, ValueError)
    assert str(info.value).startswith("unknown widget")  # not quoted like a KeyError
    other = reg.copy()
    other.register("c", 3)
    assert "c" not in reg


def test_lru_cache_by_count_and_by_bytes():
    from cyclecorr.cache import LRUCache

    by_count = LRUCache(max_items=2)
    loads = []
    for key in ("a", "b", "a", "c", "b"):
        by_count.get_or_load(key, lambda k=key: loads.append(k) or k.upper())
    assert loads == ["a", "b", "c", "b"]  # "a" reused, "b" evicted by "c" (a was used more recently)
    assert list(by_count.items) == ["c", "b"]
    by_bytes = LRUCache(max_bytes=10, sizeof=len)
    by_bytes.put("x", "12345")
    by_bytes.put("y", "123456")  # 11 bytes: the oldest goes
    assert "x" not in by_bytes and by_bytes.get("y") == "123456" and by_bytes.bytes == 6
    by_bytes.put("z", "x" * 11)  # larger than the budget: not kept, nothing else either
    assert len(by_bytes) == 0 and by_bytes.bytes == 0
    with pytest.raises(ValueError, match="sizeof"):
        LRUCache(max_bytes=1)
