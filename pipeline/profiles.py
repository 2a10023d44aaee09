"""Named profiles (``profiles/<name>.yaml``): a few params.yaml keys that switch the experiment's scale.

:func:`apply_profile` writes a profile's keys into params.yaml, keeping its comments and order
(ruamel.yaml round trip), atomically; every key of the profile must already exist in params.yaml.
"""
from __future__ import annotations

import io
import re
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML
from ruamel.yaml.error import YAMLError

from pipeline.errors import InputError
from pipeline.io import atomic_path

PROFILES_DIR = Path("profiles")


def _yaml() -> YAML:
    yaml = YAML()
    yaml.preserve_quotes = True
    yaml.width = 120
    yaml.indent(mapping=2, sequence=4, offset=2)
    return yaml


def _merge(target: Any, overlay: dict[str, Any], prefix: str, source: Path) -> list[str]:
    changed = []
    for key, value in overlay.items():
        name = f"{prefix}{key}"
        if not isinstance(target, dict) or key not in target:
            raise InputError(f"{source}: key {name!r} is not in params.yaml; a profile only sets existing keys")
        if isinstance(value, dict) and isinstance(target[key], dict):
            changed += _merge(target[key], value, f"{name}.", source)
        elif target[key] != value:
            target[key] = value
            changed.append(name)
    return changed


def apply_profile(name: str, params: Path = Path("params.yaml"), profiles_dir: Path = PROFILES_DIR) -> list[str]:
    """Write profile ``name``'s keys into ``params``; returns the dotted keys that changed. ``name`` is a
    profile's name (a file stem of ``profiles/``), never a path."""
    if not re.fullmatch(r"[A-Za-z0-9_-]+", name):
        known = sorted(p.stem for p in profiles_dir.glob("*.yaml")) if profiles_dir.is_dir() else []
        raise InputError(f"profile {name[:60]!r}: expected a profile name (letters, digits, - and _), not a path; "
                         f"known: {', '.join(known) or 'none'}")
    source = profiles_dir / f"{name}.yaml"
    if not source.is_file():
        known = sorted(p.stem for p in profiles_dir.glob("*.yaml")) if profiles_dir.is_dir() else []
        raise InputError(f"{source}: no such profile; known: {', '.join(known) or 'none'}")
    yaml = _yaml()
    try:
        overlay = yaml.load(source.read_text())
        doc = yaml.load(params.read_text())
    except (YAMLError, OSError) as exc:
        raise InputError(f"{source} or {params}: not readable YAML ({str(exc)[:80]})") from None
    if not isinstance(overlay, dict):
        raise InputError(f"{source}: expected a mapping of params.yaml keys")
    changed = _merge(doc, overlay, "", source)
    buf = io.StringIO()
    yaml.dump(doc, buf)
    with atomic_path(params) as tmp:
        tmp.write_text(buf.getvalue())
    return changed
