"""Reports read beside the paper: figure numbers, Table I, the headline numbers, the paper's bold cells, the
generated claims (seed-noise wording) and the README's generated blocks."""
from __future__ import annotations

import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import polars as pl
import pytest
from test_report import sweep, write_all
from typer.testing import CliRunner

from pipeline.report import figures, tracks
from pipeline.report.claims import claims, headline, noise, paper_headline
from pipeline.report.cli import _paper_tables, app
from pipeline.report.results import load_results
from pipeline.report.stats import paired, t_interval
from pipeline.report.tables import data_table, to_markdown
from pipeline.tasks import PAPER_STREAM
from pipeline.train.metrics import FDE, MISS_RATE

ROOT = Path(__file__).resolve().parents[1]
PAPER = json.loads((ROOT / "data" / "paper_results.json").read_text())
#: The paper's figures of its experiments (Sec. V), by number.
PAPER_FIGURES = {5: "the scenarios", 6: "R matrices of Group I", 7: "case study: test cases of T1 and T2",
                 8: "per-task FDE/MR after all tasks", 9: "MR-/FDE-BWT by buffer size"}
OURS = {6: "R_matrices", 7: "case_study", 8: "per_task", 9: "bwt_by_buffer"}


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, str]]:
    """(file name, suptitle) of every figure the figures module saves."""
    saved: list[tuple[str, str]] = []

    def save(fig: plt.Figure, path: Path) -> None:
        saved.append((path.name, fig._suptitle.get_text() if fig._suptitle else ""))
        plt.close(fig)

    monkeypatch.setattr(figures, "_save", save)
    return saved


def test_figure_numbers_and_titles_match_the_papers(tmp_path: Path, captured: list[tuple[str, str]]) -> None:
    assert set(PAPER_FIGURES) == {tracks.FIG_NUMBER, *figures.FIGURES.values()}
    assert {n: name for name, n in figures.FIGURES.items()} == OURS
    assert tracks.figure_title("DR_USA_Intersection_MA", PAPER_STREAM) == "Fig. 5 (T1 MA): DR_USA_Intersection_MA"
    sw = sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4}, noise=0.01)
    results = load_results(sw)
    figures.r_matrices(results, tmp_path / figures.figure_file("R_matrices"))
    figures.per_task(results, tmp_path / figures.figure_file("per_task"))
    figures.bwt_by_buffer(results, tmp_path / figures.figure_file("bwt_by_buffer"))
    lanes = [np.array([[-3.0, -10.0], [-3.0, 70.0]])]
    agents, valid = np.zeros((2, 10, 9)), np.ones((2, 10), dtype=bool)
    panel = {"heatmap": np.random.default_rng(0).random((174, 92)), "endpoints": np.zeros((6, 2)), "fde": 1.0}
    case = {"label": "case 1 of T1 MA", "task": 0, "lanes": lanes, "agents": agents, "valid": valid,
            "future": np.zeros((30, 2)), "panels": [[panel, panel]]}
    figures.case_study([case], ["h2c"], [1, 2], figures.figure_title("case_study", "test cases"),
                       tmp_path / figures.figure_file("case_study"), {"h2c": "H2C"}, PAPER_STREAM.shorts)
    assert len(captured) == 4
    for name, title in captured:
        number = int(name[3])
        assert name == f"fig{number}_{OURS[number]}.png" and title.startswith(f"Fig. {number}: "), (name, title)
    stds = [t for n, t in captured if n.startswith(("fig8", "fig9"))]
    assert all("sample std, ddof = 1" in t for t in stds)


def test_table_one_lists_the_data_beside_the_papers_and_the_groups() -> None:
    data = {t.short: {"train_samples": 600 + i, "test_cases": 100} for i, t in enumerate(PAPER_STREAM.tasks)}
    table = data_table(data, PAPER_STREAM, PAPER)
    rows, total = table.sections
    assert [r.method for r in rows] == [t.short for t in PAPER_STREAM.tasks]
    assert [c.mean for c in rows[0].cells] == [600, 100, 33456, 1178]
    assert [c.mean for c in total[0].cells] == [sum(600 + i for i in range(8)), 800, 252704, 10169]
    md = to_markdown(table)
    assert "33,456" in md and "252,704" in md
    assert "Group I: T1–T5 (MA, FT, LN, ZS2, OF)" in md and "Group IV: T1–T8" in md
    assert data_table(data, PAPER_STREAM).columns == ["train samples", "test cases"]


def test_paper_headline_recomputed_from_its_tables_matches_its_text() -> None:
    mr, fde = paper_headline(PAPER)
    assert abs(mr - PAPER["headline"]["mr_bwt_reduction_vs_vanilla_points"]) < 0.02  # 22.70 from rounded cells
    assert abs(fde - PAPER["headline"]["fde_bwt_reduction_vs_vanilla_m_as_stated"]) < 0.01


def test_headline_on_hand_made_runs_is_mean_and_sum_over_groups(tmp_path: Path) -> None:
    sw = sweep(tmp_path)
    write_all(sw, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4}, noise=0.01)
    values = load_results(sw).values

    def mean_of(method: str, buffer: int, group: str, metric: str) -> float:
        sel = values.filter((pl.col("method") == method) & (pl.col("buffer") == buffer) & (pl.col("group") == group)
                            & (pl.col("metric") == metric))
        return float(sel["value"].mean())

    h = headline(values, sw, 0.95)
    diff = {m: [mean_of("vanilla", 0, g, m) - mean_of("h2c", 10, g, m) for g in PAPER_STREAM.groups] for m in ("mr_bwt", "fde_bwt")}
    assert h.mr_points.mean == pytest.approx(np.mean(diff["mr_bwt"]))
    assert h.fde_m.mean == pytest.approx(np.sum(diff["fde_bwt"]))
    assert h.fde_m.n == 3 and h.fde_m.beyond_noise


def test_the_papers_best_cells_are_bold_among_its_continual_learners() -> None:
    tables = _paper_tables(PAPER, list(PAPER_STREAM.groups), [FDE, MISS_RATE])
    assert [t.key for t in tables] == ["II", "III", "IV"]
    for table in tables:
        rows = table.sections[0]
        for j in range(len(table.columns)):
            cells = [(r.method, r.cells[j]) for r in rows if r.cells[j].mean is not None]
            best = min(c.mean for m, c in cells if m != "joint")
            assert {m for m, c in cells if c.best} == {m for m, c in cells if m != "joint" and c.mean == best}
            assert not any(c.significant for _, c in cells)


def test_noise_wording_follows_the_interval() -> None:
    holds = paired({0: 1.0, 1: 2.0, 2: 1.5}, {0: 1.6, 1: 1.7, 2: 1.9}, 0.95)  # differences +0.6, -0.3, +0.4
    assert holds.lo < 0 < holds.hi
    assert noise(holds, "fde_bwt", 0.95, "B − A").startswith("within seed noise (paired 95% interval of B − A: −")
    clear = paired({0: 1.0, 1: 2.0, 2: 1.5}, {0: 1.5, 1: 2.6, 2: 1.9}, 0.95)  # +0.5, +0.6, +0.4
    assert clear.above_zero and noise(clear, "fde_bwt", 0.95, "B − A").startswith("beyond seed noise")
    assert paired({-1: 3.0}, {0: 1.0, 1: 1.1}, 0.95).n == 2  # a reference pairs with every seed
    assert t_interval([1.0], 0.95).beyond_noise is False


def test_claims_say_within_seed_noise_only_where_the_interval_holds_zero(tmp_path: Path) -> None:
    clear = sweep(tmp_path / "clear")
    write_all(clear, {"vanilla": 0.5, "der": 0.3, "h2c": 0.05, "joint": 0.0, "er": 0.4}, noise=0.01)
    r = load_results(clear)
    replay = next(b for b in claims(r.values, clear, 0.95, r.composition) if "**Replay**" in b)
    assert "H2C's is the lowest; against DER's, the runner-up, beyond seed noise" in replay
    # a memory-free extra row (LwF: forgets 0.1 m per task of age, against Vanilla's 0.5) is read at bs0 and set
    # against Vanilla too
    lwf = next(b for b in claims(r.values, clear, 0.95, r.composition) if b.startswith("- **LWF**"))
    assert "(an extra row; Group IV, no memory)" in lwf and "against Vanilla's" in lwf
    assert "LWF − Vanilla" in lwf and "beyond seed noise" in lwf
    noisy = sweep(tmp_path / "noisy")
    write_all(noisy, {"vanilla": 0.5, "der": 0.1, "h2c": 0.1, "joint": 0.0, "er": 0.4}, noise=0.3)
    r = load_results(noisy)
    bullets = claims(r.values, noisy, 0.95, r.composition)
    replay = next(b for b in bullets if "**Replay**" in b)
    assert "the runner-up, within seed noise" in replay and "the runner-up, beyond" not in replay
    assert any(b.startswith("- **Vanilla forgets**") for b in bullets)
    assert any("**Memory**" in b and "an even share would be 1" in b for b in bullets)


def test_readme_generated_blocks_equal_what_the_command_prints_today(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(ROOT)
    result = CliRunner().invoke(app, ["readme", "--check"])
    assert result.exit_code == 0, result.output
