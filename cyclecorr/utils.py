"""Small helpers shared by all modules (no imports of other cyclecorr modules)."""

from __future__ import annotations

import copy
from typing import Any, Mapping


def merge_conf(default: Mapping[str, Any], conf: Mapping[str, Any] | None) -> dict[str, Any]:
    """Merge a user configuration into a default one (recursively), rejecting unknown keys.

    Unknown keys are an error rather than silently ignored, so a typo in a config file or on the
    command line never goes unnoticed.
    """
    out = copy.deepcopy(dict(default))
    for key, value in (conf or {}).items():
        if key not in out:
            raise KeyError(f"unknown configuration key {key!r}; known keys: {sorted(out)}")
        if isinstance(out[key], Mapping) and isinstance(value, Mapping):
            out[key] = merge_conf(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def check_shape(name: str, tensor: Any, shape: tuple) -> None:
    """Check ``tensor.shape`` against ``shape``, where ``None`` entries match any size.

    Raises ``ValueError`` naming the argument, the expected and the actual shape.
    """
    actual = tuple(getattr(tensor, "shape", ()))
    ok = len(actual) == len(shape) and all(e is None or e == a for e, a in zip(shape, actual))
    if not ok:
        expected = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(actual)}")
