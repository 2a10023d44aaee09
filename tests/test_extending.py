"""Extending the toolkit in one place each: a metric declared once reaches the runs, reports/metrics.json and
`h2c-report tables`; a method of another package joins through its entry point (the full `dvc repro` path:
tests/test_plugin_e2e.py); a task stream other than the paper's."""
from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import pytest
from test_report import write_reports
from test_run import CFG, MODEL, C, fake_stream
from tiny_pipeline import tiny_settings
from typer.testing import CliRunner

from pipeline import metric as metric_registry
from pipeline.io import write_json
from pipeline.metric import Metric, declared
from pipeline.params import ParamsError
from pipeline.report.cli import app
from pipeline.report.results import REFERENCE_LABELS, Sweep, load_results
from pipeline.tasks import PAPER_STREAM, Stream
from pipeline.train import learners
from pipeline.train.learners import registry
from pipeline.train.metrics import fde
from pipeline.train.model import HeatmapPredictor
from pipeline.train.reference import REFERENCES, evaluate_reference
from pipeline.train.run import Run

TOY = Metric("fde_x2", "R_FDEx2", "FDE x2", "m", 1.0, description="twice the FDE (a toy metric of a test)",
             per_sample=lambda ends, batch: 2 * fde(ends, batch["target"]))


@pytest.fixture
def toy_metric(monkeypatch: pytest.MonkeyPatch) -> Metric:
    declared()  # the built-in metrics first
    monkeypatch.setitem(metric_registry._REGISTRY, TOY.key, TOY)
    return TOY


def test_a_declared_metric_reaches_the_runs_the_reports_and_the_tables(tmp_path: Path, toy_metric: Metric) -> None:
    tasks = fake_stream(2)
    stream = Stream(tuple(t.task for t in tasks), {"I": 1, "II": 2})
    sweep = Sweep(seeds=(0, 1), main_buffer=4, methods=("der",), buffer_sizes=(4,), extra_methods=(),
                  runs_dir=tmp_path / "runs", labels={m: spec.label for m, spec in learners.methods().items()}
                  | REFERENCE_LABELS, metrics=declared(), stream=stream)
    for key in sweep.runs():
        cfg = dataclasses.replace(CFG, settings=tiny_settings(key.method))
        summary = Run(key.method, key.seed, key.buffer, tasks, cfg, sweep.run_dir(key), lambda: HeatmapPredictor(MODEL, C),
                      progress=False, groups=stream.groups).execute()
        assert "R_FDEx2" in summary and summary["R_FDEx2"][1][0] == pytest.approx(2 * summary["R_FDE"][1][0])
        assert summary["groups"]["II"]["fde_x2_avg"] == pytest.approx(2 * summary["groups"]["II"]["fde_avg"])
    reference = {name: {t.task.short: evaluate_reference(name, t.test) for t in tasks} for name in REFERENCES}
    assert reference["cv"]["MA"]["fde_x2"] == pytest.approx(2 * reference["cv"]["MA"]["fde"])
    write_json(sweep.runs_dir / "reference" / "metrics.json",
               {"tasks": list(stream.shorts), "train_samples": {"MA": 12, "FT": 12}, "predictors": reference})
    reports = write_reports(load_results(sweep), tmp_path / "reports", 24)
    saved = json.loads((reports / "metrics.json").read_text())
    assert saved["groups"]["II"]["der"]["fde_x2_avg"]["n"] == 2 and "fde_x2_bwt" in saved["buffer_sizes"]["der"]["bs4"]
    out = CliRunner().invoke(app, ["tables", "--reports", str(reports), "-f", "markdown"])
    assert out.exit_code == 0, out.output
    assert "FDE x2-AVG and FDE x2-BWT (m), not in the paper: twice the FDE" in out.output
    assert "| II FDE x2-AVG |" in out.output.replace("| II FDE x2-AVG | II FDE x2-BWT |", "| II FDE x2-AVG |")
    only = CliRunner().invoke(app, ["tables", "--reports", str(reports), "-f", "csv", "-m", "fde_x2"])
    assert only.exit_code == 0 and {line.split(",")[0] for line in only.output.splitlines()[1:]} == {"fde_x2", "IV"}
    unknown = CliRunner().invoke(app, ["tables", "--reports", str(reports), "-m", "ade"])
    assert unknown.exit_code == 1 and "--metric 'ade': expected one of fde, mr, mr_2m, fde_x2" in unknown.output


def test_a_metric_may_not_take_another_ones_matrix() -> None:
    declared()
    with pytest.raises(ValueError, match="metrics 'fde' and 'fde2' both write the matrix R_FDE"):
        metric_registry.register_metric(dataclasses.replace(TOY, key="fde2", matrix="R_FDE"))


@pytest.fixture
def plugin_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder on sys.path holding an installed-looking package (a dist-info with entry points); the registry is
    reloaded from scratch and restored afterwards."""
    learners.methods()
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_LOADED", False)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def _install(site: Path, module: str, source: str) -> None:
    (site / f"{module}.py").write_text(textwrap.dedent(source))
    info = site / f"{module}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[h2c.methods]\n{module} = {module}\n")


def test_an_entry_point_registers_a_method_after_the_built_in_ones(plugin_path: Path) -> None:
    _install(plugin_path, "toy_method", """
        from pipeline.train.learners import Setting, register
        from pipeline.train.learners.vanilla import Vanilla

        register("toy", label="Toy", settings=(Setting("weight", float, 0.0),), memory=False)(Vanilla)
    """)
    known = learners.methods()
    assert list(known)[-1] == "toy" and known["toy"].source == "toy_method" and known["toy"].setting_names == ("weight",)
    assert not known["toy"].memory and "vanilla" in known


def test_a_broken_plug_in_is_named(plugin_path: Path) -> None:
    _install(plugin_path, "broken_method", "raise RuntimeError('no GPU here')\n")
    with pytest.raises(ImportError, match=r"entry point broken_method = 'broken_method' \(group h2c.methods\) failed "
                                          r"to load: RuntimeError: no GPU here"):
        learners.methods()


def test_a_name_taken_by_a_built_in_method_is_refused(plugin_path: Path) -> None:
    _install(plugin_path, "clash_method", """
        from pipeline.train.learners import register
        from pipeline.train.learners.vanilla import Vanilla

        register("der", label="Not DER", memory=False)(Vanilla)
    """)
    with pytest.raises(ImportError, match=r"method 'der' is registered twice: by pipeline.train.learners.der and by "
                                          r"clash_method"):
        learners.methods()


def test_a_stream_is_data_in_any_order_with_groups_as_lengths_or_prefixes() -> None:
    params = {"stream": {t.scenario: {"task": 8 - t.index, "short": t.short, "kind": t.kind} for t in PAPER_STREAM.tasks},
              "groups": {"first": ["ZS0", "GL"], "all": 8}}
    stream = Stream.from_params(params)  # the positions, not the mapping's order, make the order
    assert stream.shorts[:2] == ("ZS0", "GL") and [t.index for t in stream.tasks] == list(range(8))
    assert stream.groups == {"first": 2, "all": 8} and Stream.from_json(stream.to_json()) == stream
    assert Stream.from_params(PAPER_STREAM.to_json()) == PAPER_STREAM
    with pytest.raises(ParamsError, match=r"groups.'first' is \['GL'\]; a group is a prefix of the stream"):
        Stream.from_params({**params, "groups": {"first": ["GL"]}})
    with pytest.raises(ParamsError, match=r"groups.'big' is 9; expected a number of leading tasks in 1..8"):
        Stream.from_params({**params, "groups": {"big": 9}})
    with pytest.raises(ParamsError, match=r"two groups span the same tasks"):
        Stream.from_params({**params, "groups": {"a": 2, "b": ["ZS0", "GL"]}})
    twice = {**params["stream"], "DR_USA_Intersection_MA": {"task": 1, "short": "MA", "kind": "intersection"}}
    with pytest.raises(ParamsError, match=r"stream: two scenarios are task 1; expected positions 1..8, each once"):
        Stream.from_params({**params, "stream": twice})
