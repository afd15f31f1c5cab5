"""Reusing finished work in the benchmarks only when it was made with the same settings.

A benchmark that resumes across sittings marks a finished run (or data set) with ``done.json``.
Reusing it because that file exists, whatever settings made it, silently mixes results of other
settings into a table. Here a record holds ``key``: a hash of the settings that decide the result;
it is reused only when the key is the one the current settings give, and a folder made with other
settings is set aside (renamed, never deleted) before the work is done again.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger("benchmarks.reuse")

# What a training configuration cannot show: the meaning of a loss changed in the code. Added to
# the settings of runs with that loss (``with_loss_semantics``), so that their earlier runs are not
# reused.
LOSS_SEMANTICS = {"cycle+identical": "lambda weighs the paper's sums, one normaliser (losses/combined.py)"}


def with_loss_semantics(settings: dict[str, Any], loss: str) -> dict[str, Any]:
    """``settings`` plus ``loss_semantics`` where ``LOSS_SEMANTICS`` names ``loss`` (other losses'
    keys stay as they were)."""
    return {**settings, "loss_semantics": LOSS_SEMANTICS[loss]} if loss in LOSS_SEMANTICS else settings


# Training configuration keys renamed without a change of meaning (new -> former name, per
# section): keys of settings are computed with the former names (``with_former_key_names``), so
# that work finished before the rename is reused.
FORMER_KEY_NAMES = {("data", "rgbd"): {"gap_range": "gaps", "num_points": "points"},
                    ("data", "collage"): {"num_points": "points"}}


def with_former_key_names(conf: dict[str, Any]) -> dict[str, Any]:
    """A copy of the training configuration ``conf`` (JSON-able: paths and other objects by their
    ``str``) with the keys of ``FORMER_KEY_NAMES`` under their former names."""
    out = json.loads(json.dumps(conf, default=str))
    for path, names in FORMER_KEY_NAMES.items():
        section = out
        for part in path:
            section = section.get(part) if isinstance(section, dict) else None
        if isinstance(section, dict):
            for new, old in names.items():
                if new in section:
                    section[old] = section.pop(new)
    return out


# Training configuration sections added after runs were keyed, at the value that changes nothing
# (the option off): left out of keys (``keyed_conf``), so that work finished before they existed
# is reused; a run with the option on gets a key of its own.
ADDED_LATER = {"joint_collage": {"weight": 0.0}}


def keyed_conf(conf: dict[str, Any]) -> dict[str, Any]:
    """The training configuration ``conf`` as keys see it: renamed keys under their former names
    (``with_former_key_names``) and the sections of ``ADDED_LATER`` left out where they hold their
    neutral value."""
    out = with_former_key_names(conf)
    for section, neutral in ADDED_LATER.items():
        if out.get(section) == neutral:
            del out[section]
    return out


def config_key(settings: Any) -> str:
    """A short hash of JSON-able ``settings`` (key order does not matter; paths and other objects by
    their ``str``)."""
    text = json.dumps(settings, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


def read_record(path: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def matching_record(path: Path, key: str) -> dict[str, Any] | None:
    """The record at ``path`` (e.g. ``done.json``) when it exists and was written for ``key``."""
    record = read_record(path)
    return record if record is not None and record.get("key") == key else None


def set_aside(folder: Path, reason: str) -> Path | None:
    """Rename ``folder`` (work of other settings) to ``<name>.old-<n>`` next to it; ``None`` when it
    does not exist."""
    folder = Path(folder)
    if not folder.exists():
        return None
    n = 1
    while (target := folder.with_name(f"{folder.name}.old-{n}")).exists():
        n += 1
    folder.rename(target)
    log.warning("%s: %s; moved to %s, doing it again", folder, reason, target.name)
    return target


def settings_changes(old: Any, new: Any, limit: int = 8) -> str:
    """The leaves where two nested settings differ, as ``a.b: 0 -> 1`` joined by ``, `` (at most
    ``limit``, then how many more); ``""`` when they agree."""
    def leaves(x: Any, prefix: str = "") -> dict[str, Any]:
        if isinstance(x, dict):
            return {k: v for key, val in x.items() for k, v in leaves(val, f"{prefix}{key}.").items()}
        return {prefix[:-1]: x}

    a, b = leaves(old), leaves(new)
    changed = [f"{k}: {a.get(k, '(absent)')} -> {b.get(k, '(absent)')}"
               for k in sorted(a.keys() | b.keys()) if a.get(k, ...) != b.get(k, ...)]
    more = f" and {len(changed) - limit} more" if len(changed) > limit else ""
    return ", ".join(changed[:limit]) + more


def claim(folder: Path, key: str, marker: str = "key.json", changes: str = "") -> None:
    """Make ``folder`` hold the work of ``key``: a folder written for another key (or before keys
    existed) is set aside, then ``folder/marker`` records ``key`` (before the work starts, so a
    killed run is continued only with the same settings). ``changes``: what differs from the
    folder's settings, for the message (``settings_changes``)."""
    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        record = read_record(folder / marker)
        if record is None or record.get("key") != key:
            why = "made with other settings" if record else "made without a settings key"
            set_aside(folder, f"{why} ({changes})" if changes else why)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / marker).write_text(json.dumps({"key": key}))
