"""Reading ``params.yaml``: bounded loading, one typed model per section (:class:`Section`, :func:`parse`), a
stage's view of only the keys dvc.yaml declares for it (:func:`stage_params`), and hashing."""
from __future__ import annotations

import difflib
import hashlib
import json
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, TypeVar, get_args, get_origin

import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, TypeAdapter, ValidationError
from pydantic_core import PydanticCustomError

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


def _unknown_key(prefix: str, key: str, known: list[str]) -> str:
    hint = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    return (f"unknown key {prefix}.{cut(key)}" + (f" (did you mean {prefix}.{hint[0]}?)" if hint else "")
            + f"; {prefix} takes: {', '.join(known)}")


def number_problem(value: Any, *, integer: bool = False, low: float | None = None, high: float | None = None,
                   low_open: bool = False) -> str | None:
    """What is wrong with ``value`` as a number (an int when ``integer``; YAML's ``1.0`` counts as an
    integer) in ``[low, high]`` (``(low, high]`` when ``low_open``): ``"expected ..."``, or None."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    ok = ok and value == value and value not in (float("inf"), float("-inf"))
    ok = ok and (not integer or float(value).is_integer())
    ok = ok and (low is None or (value > low if low_open else value >= low)) and (high is None or value <= high)
    if ok:
        return None
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"<= {high:g}")
    return f"expected {'an integer' if integer else 'a number'}{' ' + ' and '.join(bounds) if bounds else ''}"


# --- typed sections -------------------------------------------------------------------------------------------
# Every section of params.yaml is one pydantic model (a :class:`Section`) beside the code that uses it; scalars
# are the annotated types below (own checks: YAML's `true` is no number, `1.0` is an integer, no NaN), and
# :func:`parse` turns pydantic's errors into one ParamsError naming the file, the dotted key and what was
# expected (an unknown key with a did-you-mean and the keys its section takes).


class Section(BaseModel):
    """A params.yaml section: unknown keys are errors, values are read-only once checked. Read params with
    :func:`parse` (its errors name the file and the key); a model built in code (``ModelConfig(channels=6)``)
    raises pydantic's ValidationError, a ValueError."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def problem(text: str) -> PydanticCustomError:
    """The error a section's own validator raises: ``text`` is what was expected (``"expected ..."``)."""
    return PydanticCustomError("params", "{expected}", {"expected": text})


def Number(*, integer: bool = False, low: float | None = None, high: float | None = None, low_open: bool = False) -> Any:
    """An annotated int (``integer``) or float in a range, checked by :func:`number_problem`."""

    def check(value: Any) -> Any:
        expected = number_problem(value, integer=integer, low=low, high=high, low_open=low_open)
        if expected:
            raise problem(expected)
        return int(value) if integer else float(value)

    return Annotated[int if integer else float, BeforeValidator(check)]


def _path(value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise problem("expected a path (a non-empty string)")
    return value


def _name(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise problem("expected a name (a non-empty string)")
    return value


def non_empty(values: list[Any]) -> list[Any]:
    """A list validator (``AfterValidator(non_empty)``): at least one value."""
    if not values:
        raise problem("expected a non-empty list")
    return values


def distinct(values: list[Any]) -> list[Any]:
    """A list validator (``AfterValidator(distinct)``): each value once."""
    twice = sorted({str(v) for v in values if values.count(v) > 1})
    if twice:
        raise problem(f"expected each value once ({', '.join(twice)} is listed twice)")
    return values


#: A path given in params (a non-empty string; relative to the project root).
PathStr = Annotated[str, BeforeValidator(_path)]
#: A name (a non-empty string).
Name = Annotated[str, BeforeValidator(_name)]
#: A seed: an integer in 0..2^63-1.
Seed = Number(integer=True, low=0, high=2**63 - 1)

S = TypeVar("S", bound=BaseModel)


def parse(model: type[S], params: dict[str, Any], key: str, source: str = "params.yaml") -> S:
    """params ``key`` (dotted) checked as ``model``; a :class:`ParamsError` naming ``source`` and the key."""
    return parse_value(model, get(params, key, source), key, source)


def parse_value(model: type[S], value: Any, key: str, source: str = "params.yaml") -> S:
    """``value`` (params ``key``) checked as ``model``."""
    if not isinstance(value, dict):
        known = ", ".join(model.model_fields)
        raise ParamsError(f"{source}: {key} is {clip(value)}; expected a mapping of the keys {known}")
    try:
        return model.model_validate(value)
    except ValidationError as exc:
        raise ParamsError(f"{source}: {_describe(_most_specific(exc), model, key)}") from None


def _most_specific(exc: ValidationError) -> Any:
    """Of pydantic's errors (a union tries each member), the one deepest in the params; at one depth an unknown
    key first (a misspelt key is named as such, not as the missing key it was meant to be), then our own checks,
    a missing key last."""
    rank = {"extra_forbidden": 3, "params": 2, "missing": 0}
    return max(exc.errors(), key=lambda e: (len([p for p in e["loc"] if not _is_type_tag(str(p))]),
                                            rank.get(e["type"], 1)))


def _describe(error: Any, model: type[BaseModel], key: str) -> str:
    loc = tuple(str(part) for part in error["loc"] if not str(part).startswith("function-"))
    # pydantic names a union's member in the location ("float", "dict[str,...]"): not a params key
    loc = tuple(part for part in loc if not _is_type_tag(part))
    dotted = ".".join((key, *map(key_part, loc)))
    kind = error["type"]
    if kind == "extra_forbidden":
        parent = _model_at(model, loc[:-1])
        known = list(parent.model_fields) if parent is not None else []
        return _unknown_key(".".join((key, *loc[:-1])), loc[-1], known)
    if kind == "missing":
        return f"missing key {dotted!r}"
    if kind == "params":
        return f"{dotted} is {clip(error['input'])}; {error['msg']}"
    if kind == "value_error":
        return f"{dotted}: {str(error['msg']).removeprefix('Value error, ')}"
    message = str(error["msg"])
    message = message[0].lower() + message[1:]
    return f"{dotted} is {clip(error['input'])}; expected {message.removeprefix('input should be ')}"


def key_part(part: Any) -> str:
    """A key in a dotted name: as it is when a plain name, quoted otherwise (``stream.'../MA'``)."""
    return part if isinstance(part, str) and re.fullmatch(r"[A-Za-z0-9_]+", part) else repr(cut(str(part)))


def _is_type_tag(part: str) -> bool:
    return part in {"int", "float", "str", "bool", "list", "tuple"} or "[" in part or part.startswith("literal")


def _model_at(model: type[BaseModel], loc: tuple[str, ...]) -> type[BaseModel] | None:
    """The section model that holds the key at ``loc`` (through nested models and ``dict[str, Model]``)."""
    node: Any = model
    for part in loc:
        if isinstance(node, type) and issubclass(node, BaseModel):
            if part not in node.model_fields:
                return None
            node = node.model_fields[part].annotation
        elif get_origin(node) is dict:
            node = get_args(node)[1]
        else:
            return None
    return node if isinstance(node, type) and issubclass(node, BaseModel) else None


def field_value(model: type[BaseModel], params: dict[str, Any], key: str, source: str = "params.yaml") -> Any:
    """One key of a section (``key`` = ``<section>.<field>``) checked as its field of ``model``, for a stage that
    declares that key only (``data.samples_dir``) and must not read the rest of the section."""
    section, name = key.rsplit(".", 1)
    info = model.model_fields[name]
    adapter = TypeAdapter(Annotated[info.annotation, *info.metadata])  # type: ignore[valid-type]
    value = get(params, key, source)
    try:
        return adapter.validate_python(value)
    except ValidationError as exc:
        error = _most_specific(exc)
        error = {**error, "loc": (name, *error["loc"])}
        raise ParamsError(f"{source}: {_describe(error, model, section)}") from None


class DataParams(Section):
    """``data:``: where the tracks, the maps and the samples are (paths relative to the project root)."""

    raw_root: PathStr  # <raw_root>/{train,val}/<SCENARIO>_{train,val}.csv, INTERACTION v1.2 format
    maps_dir: PathStr  # <maps_dir>/<SCENARIO>.osm, lanelet2
    samples_dir: PathStr  # <samples_dir>/{train,val}/<SCENARIO>.parquet


def check_data_section(params: dict[str, Any], source: str = "params.yaml") -> DataParams:
    """The ``data:`` section, checked (:class:`DataParams`)."""
    return parse(DataParams, params, "data", source)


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


# --- a stage's declared params ----------------------------------------------------------------------------------


class UndeclaredParamError(ParamsError):
    """A stage read a params key that its ``params:`` in dvc.yaml does not declare (DVC would not rerun it
    when that key changes): a bug of the stage, not of the user's params."""


class _Declared(dict):  # type: ignore[type-arg]
    """A mapping of the declared keys only; reading a key that params has but the stage did not declare raises."""

    def __init__(self, data: dict[str, Any], withheld: dict[str, Any], path: str, stage: str) -> None:
        super().__init__(data)
        self._withheld, self._path, self._stage = withheld, path, stage

    def _refuse(self, key: Any) -> UndeclaredParamError:
        dotted = f"{self._path}.{key}" if self._path else str(key)
        return UndeclaredParamError(
            f"stage {self._stage} reads params key {dotted!r}, which dvc.yaml does not declare for it (DVC would not "
            "rerun the stage when it changes): add it to the stage's params in dvc.yaml and to its PARAMS")

    def __missing__(self, key: Any) -> Any:
        if key in self._withheld:
            raise self._refuse(key)
        raise KeyError(key)

    def get(self, key: Any, default: Any = None) -> Any:
        if key not in self and key in self._withheld:
            raise self._refuse(key)
        return super().get(key, default)

    def __contains__(self, key: object) -> bool:
        if not super().__contains__(key) and key in self._withheld:
            raise self._refuse(key)
        return super().__contains__(key)


def declared_params(params: dict[str, Any], keys: Iterable[str], stage: str) -> dict[str, Any]:
    """``params`` cut to the dotted ``keys`` a stage declares in dvc.yaml (a key gives its whole subtree);
    reading any other key that ``params`` has raises :class:`UndeclaredParamError`. A declared key that
    ``params`` lacks stays absent (the stage's own check reports it missing)."""
    keys = [tuple(k.split(".")) for k in keys]

    def cut_node(node: Any, path: tuple[str, ...]) -> Any:
        if any(k == path for k in keys) or not isinstance(node, dict):
            return node
        kept = {key: cut_node(value, (*path, str(key))) for key, value in node.items()
                if any(k[: len(path) + 1] == (*path, str(key)) for k in keys)}
        withheld = {key: value for key, value in node.items() if key not in kept}
        return _Declared(kept, withheld, ".".join(path), stage)

    return cut_node(params, ())


def stage_params(path: str | Path, keys: Iterable[str], stage: str) -> dict[str, Any]:
    """The parameters file at ``path`` (:func:`load_params`), as the stage ``stage`` may read it: the ``keys`` that
    dvc.yaml declares for it (:func:`declared_params`; a test checks the stage modules' lists against DVC's index)."""
    return declared_params(load_params(path), keys, stage)


def run_dir(runs_dir: str | Path, method: str, buffer_size: int, seed: int) -> Path:
    """A run's directory: ``<train.runs_dir>/<method>/bs<buffer>/seed<seed>`` (dvc.yaml's train outputs)."""
    return Path(runs_dir) / method / f"bs{buffer_size}" / f"seed{seed}"


def params_hash(section: Any) -> str:
    """sha256 of the canonical JSON of ``section`` (key order does not matter)."""
    blob = json.dumps(section, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()
