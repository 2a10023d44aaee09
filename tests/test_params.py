"""params.yaml: one typed model per section, errors that name the file and the key, and each stage reading only
the keys that dvc.yaml declares for it (checked against DVC's own index)."""
from __future__ import annotations

import importlib
import shlex
from pathlib import Path

import pytest

from pipeline.data.samples import PreprocessConfig
from pipeline.params import (
    DataParams,
    ParamsError,
    UndeclaredParamError,
    declared_params,
    field_value,
    load_params,
    parse,
)
from pipeline.report.aggregate import ReportParams
from pipeline.report.results import SweepParams
from pipeline.sim.config import SimulateParams
from pipeline.sweep.engine import DaskParams
from pipeline.tasks import Stream
from pipeline.train.learners.registry import get_method
from pipeline.train.model import ModelConfig
from pipeline.train.run import TrainParams

ROOT = Path(__file__).resolve().parents[1]

#: params.yaml's sections with a model of their own (stream, groups and methods: below)
SECTIONS = {"data": DataParams, "simulate": SimulateParams, "preprocess": PreprocessConfig, "train": TrainParams,
            "sweep": SweepParams, "model": ModelConfig, "report": ReportParams, "dask": DaskParams}


def _declared_by_stage() -> dict[str, tuple[str, list[str]]]:
    """DVC's index of dvc.yaml: stage name -> (its command, the params keys it declares)."""
    from dvc.dependency.param import ParamsDependency  # here: DVC takes 1-2 s to import in every test worker
    from dvc.repo import Repo

    with Repo(str(ROOT)) as repo:
        out = {}
        for stage in repo.index.stages:
            keys = [key for dep in stage.deps if isinstance(dep, ParamsDependency) for key in dep.params]
            out[stage.addressing] = (stage.cmd, keys)
    return out


def _module_params(cmd: str) -> list[str]:
    """The PARAMS of the stage module ``cmd`` runs, formatted with its --scenario / --method."""
    argv = shlex.split(cmd)
    module = importlib.import_module(argv[argv.index("-m") + 1])
    options = {argv[i].removeprefix("--"): argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("--")}
    return [key.format(**options) for key in module.PARAMS]


def test_every_stage_module_reads_exactly_the_params_dvc_yaml_declares_for_it() -> None:
    stages = _declared_by_stage()
    kinds = {name.split("@")[0] for name in stages}
    assert {"simulate", "tracks", "preprocess", "reference", "train", "train-extra", "train-nomem", "aggregate"} <= kinds
    for name, (cmd, declared) in stages.items():
        assert sorted(_module_params(cmd)) == sorted(declared), name


def test_the_shipped_params_parse_section_by_section() -> None:
    params = load_params(ROOT / "params.yaml")
    assert set(params) == {*SECTIONS, "stream", "groups", "methods"}
    for section, model in SECTIONS.items():
        assert isinstance(parse(model, params, section), model)
    stream = Stream.from_params(params)
    assert len(stream) == len(params["stream"]) and set(stream.groups) == set(params["groups"])
    for method, settings in params["methods"].items():
        assert get_method(method).parse_settings(settings) == settings


def test_an_undeclared_read_fails_and_a_declared_one_passes() -> None:
    params = {"data": {"samples_dir": "s", "raw_root": "r"}, "train": {"lr": 0.1}, "stream": {"MA": 1}}
    view = declared_params(params, ["data.samples_dir", "train"], "demo")
    assert view["data"]["samples_dir"] == "s" and view["train"] == {"lr": 0.1}
    for read in (lambda: view["stream"], lambda: view["data"]["raw_root"], lambda: view["data"].get("raw_root"),
                 lambda: "raw_root" in view["data"]):
        with pytest.raises(UndeclaredParamError, match=r"stage demo reads params key '(stream|data.raw_root)', which "
                                                       r"dvc.yaml does not declare for it"):
            read()
    with pytest.raises(KeyError):  # absent from params altogether: the stage's own check names it missing
        view["model"]
    assert view.get("model") is None and "model" not in view


def test_an_error_names_the_file_given_the_key_and_what_was_expected(tmp_path: Path) -> None:
    params = load_params(ROOT / "params.yaml")
    params["simulate"] = {**params["simulate"], "arival_rate": 1}
    with pytest.raises(ParamsError, match=r"^exp.yaml: unknown key simulate.arival_rate \(did you mean "
                                          r"simulate.arrival_rate\?\); simulate takes: "):
        parse(SimulateParams, params, "simulate", "exp.yaml")
    params["model"] = {**params["model"], "depth": True}  # YAML's true is no number
    with pytest.raises(ParamsError, match=r"^exp.yaml: model.depth is True; expected an integer >= 1"):
        parse(ModelConfig, params, "model", "exp.yaml")
    del params["data"]["maps_dir"]
    with pytest.raises(ParamsError, match=r"^exp.yaml: missing key 'data.maps_dir'"):
        parse(DataParams, params, "data", "exp.yaml")
    with pytest.raises(ParamsError, match=r"^exp.yaml: data.samples_dir is ''; expected a path"):
        field_value(DataParams, {"data": {"samples_dir": ""}}, "data.samples_dir", "exp.yaml")
    with pytest.raises(ParamsError, match=r"^exp.yaml: stream.'\.\./MA': expected a scenario name"):
        Stream.from_params({"stream": {"../MA": {"task": 1, "short": "MA", "kind": "merging"}}, "groups": {"I": 1}},
                           "exp.yaml")
