"""Reading ``params.yaml`` and hashing the parameters a stage depends on."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import yaml


class ParamsError(ValueError):
    """A missing or malformed key in params.yaml."""


def load_params(path: str | Path = "params.yaml") -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameters file not found")
    try:
        params = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(params, dict):
        raise ParamsError(f"{path}: expected a mapping at top level")
    return params


def get(params: dict[str, Any], dotted: str, source: str = "params.yaml") -> Any:
    """Value at ``a.b.c``; a clear error naming the key when it is absent."""
    node: Any = params
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ParamsError(f"{source}: missing key {dotted!r}")
        node = node[part]
    return node


def params_hash(section: Any) -> str:
    """sha256 of the canonical JSON of ``section`` (key order does not matter)."""
    blob = json.dumps(section, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()
