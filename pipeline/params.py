"""Reading ``params.yaml``, checking its sections' keys and hashing the parameters a stage depends on."""
from __future__ import annotations

import difflib
import hashlib
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from pipeline.errors import clip, cut


class ParamsError(ValueError):
    """A missing or malformed key in params.yaml."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """A safe loader that refuses a key given twice in one mapping (YAML keeps the last silently)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
        try:
            duplicate = key in seen
        except TypeError:  # unhashable key: let the default constructor report it
            break
        if duplicate:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {clip(key)} (first given on line {seen[key] + 1})", key_node.start_mark
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


#: Bounds of a parameters file: bytes, nesting depth and values after YAML aliases are expanded (a "billion
#: laughs" file of 1 KB expands to 10^9 values; params.yaml holds about 300).
MAX_PARAMS_BYTES = 1 << 20
MAX_PARAMS_DEPTH = 20
MAX_PARAMS_VALUES = 100_000


def _check_size(params: Any, path: Path) -> None:
    """Walk ``params`` as code that reads it would (aliases expanded), stopping at the bounds."""
    seen = 0
    stack: list[tuple[Any, int]] = [(params, 0)]
    while stack:
        node, depth = stack.pop()
        seen += 1
        if seen > MAX_PARAMS_VALUES:
            raise ParamsError(f"{path}: expands to more than {MAX_PARAMS_VALUES:,} values (YAML aliases of aliases?); "
                              "expected a plain parameters file")
        if depth > MAX_PARAMS_DEPTH:
            raise ParamsError(f"{path}: nested deeper than {MAX_PARAMS_DEPTH} levels; expected a plain parameters file")
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)


def load_params(path: str | Path = "params.yaml") -> dict[str, Any]:
    """The parameters file, bounded (:data:`MAX_PARAMS_BYTES`, depth, expanded size), with unique keys."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: parameters file not found")
    if path.stat().st_size > MAX_PARAMS_BYTES:
        raise ParamsError(f"{path}: {path.stat().st_size:,} bytes; expected a parameters file of at most "
                          f"{MAX_PARAMS_BYTES:,} bytes")
    try:
        params = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML: {_yaml_error_text(exc)}") from None
    except RecursionError:
        raise ParamsError(f"{path}: nested too deeply to read; expected a plain parameters file") from None
    except (UnicodeDecodeError, OSError) as exc:
        raise ParamsError(f"{path}: not a readable text file ({cut(str(exc), 100)})") from None
    if not isinstance(params, dict):
        raise ParamsError(f"{path}: expected a mapping at top level")
    _check_size(params, path)
    return params


def _yaml_error_text(exc: yaml.YAMLError) -> str:
    """One line: 'line L, column C: problem' (YAML's own message spans several lines)."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    text = " ".join(str(problem).split())
    if mark is not None:
        text = f"line {mark.line + 1}, column {mark.column + 1}: {text}"
    return cut(text, 300)


def get(params: dict[str, Any], dotted: str, source: str = "params.yaml") -> Any:
    """Value at ``a.b.c``; a clear error naming the key when it is absent."""
    node: Any = params
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ParamsError(f"{source}: missing key {dotted!r}")
        node = node[part]
    return node


def check_keys(section: Any, known: Iterable[str], prefix: str, source: str = "params.yaml") -> None:
    """``section`` must be a mapping whose keys are all in ``known``; an unknown key is a
    :class:`ParamsError` naming ``<prefix>.<key>`` with a did-you-mean and the known keys."""
    known = list(known)
    if not isinstance(section, dict):
        raise ParamsError(f"{source}: {prefix!r} is {clip(section)}; expected a mapping of the keys {', '.join(known)}")
    for key in section:
        if key not in known:
            hint = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
            raise ParamsError(
                f"{source}: unknown key {prefix}.{cut(str(key))}"
                + (f" (did you mean {prefix}.{hint[0]}?)" if hint else "")
                + f"; {prefix} takes: {', '.join(known)}"
            )


def number(value: Any, key: str, *, integer: bool = False, low: float | None = None, high: float | None = None,
           low_open: bool = False, source: str = "params.yaml") -> Any:
    """``value`` checked as a number (an int when ``integer``; YAML's ``1.0`` counts as an integer) in
    ``[low, high]`` (``(low, high]`` when ``low_open``); a :class:`ParamsError` naming ``key`` otherwise."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and value == value and value not in (float("inf"), float("-inf"))
    ok = ok and (not integer or float(value).is_integer())
    ok = ok and (low is None or (value > low if low_open else value >= low)) and (high is None or value <= high)
    if not ok:
        kind = "an integer" if integer else "a number"
        bounds = []
        if low is not None:
            bounds.append(f"{'>' if low_open else '>='} {low:g}")
        if high is not None:
            bounds.append(f"<= {high:g}")
        raise ParamsError(f"{source}: {key} is {clip(value)}; expected {kind}{' ' + ' and '.join(bounds) if bounds else ''}")
    return int(value) if integer else float(value)


#: The keys of params.yaml's ``data:`` section (each a path).
DATA_KEYS: tuple[str, ...] = ("raw_root", "maps_dir", "samples_dir")


def check_data_section(params: dict[str, Any], source: str = "params.yaml") -> dict[str, str]:
    """The ``data:`` section: only :data:`DATA_KEYS`, each a non-empty path string."""
    section = get(params, "data", source)
    check_keys(section, DATA_KEYS, "data", source)
    for key, value in section.items():
        if not isinstance(value, str) or not value.strip():
            raise ParamsError(f"{source}: data.{key} is {clip(value)}; expected a path (a non-empty string)")
    return section


def check_runs_dir(params: dict[str, Any], source: str = "params.yaml") -> Path:
    """``train.runs_dir``: a path inside the project, the working directory (runs are its DVC outputs)."""
    value = get(params, "train.runs_dir", source)
    if not isinstance(value, str) or not value.strip():
        raise ParamsError(f"{source}: train.runs_dir is {clip(value)}; expected a path (a non-empty string)")
    path, root = Path(value), Path.cwd().resolve()
    real = (root / path).resolve()
    if real != root and root not in real.parents:
        raise ParamsError(f"{source}: train.runs_dir {value!r} leads out of the project ({root}); expected a path "
                          "inside it (the runs are this repository's DVC outputs), e.g. runs")
    return path


def run_dir(runs_dir: str | Path, method: str, buffer_size: int, seed: int) -> Path:
    """A run's directory: ``<train.runs_dir>/<method>/bs<buffer>/seed<seed>`` (dvc.yaml's train outputs)."""
    return Path(runs_dir) / method / f"bs{buffer_size}" / f"seed{seed}"


def params_hash(section: Any) -> str:
    """sha256 of the canonical JSON of ``section`` (key order does not matter)."""
    blob = json.dumps(section, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()
