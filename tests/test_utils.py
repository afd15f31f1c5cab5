"""The shared configuration helpers: one ``KEY=VALUE`` syntax, one registry behaviour."""

from __future__ import annotations

import pytest

from cyclecorr.utils import nested, parse_key_value, parse_override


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
