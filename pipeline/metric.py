"""The metrics of the study, each declared once: name, result matrix, unit, scale and how it is computed.

A :class:`Metric` is a per-sample value of the predicted endpoints (``per_sample``); its mean over a
task's test set fills one entry of the run's result matrix ``matrix`` (metrics.json), and its group
summaries ``<key>_avg`` / ``<key>_bwt`` are ``scale`` times AVG / BWT of that matrix, in ``unit``.
Evaluation, summaries, tables, plots and figures iterate over :func:`declared`: the built-in metrics
of :mod:`pipeline.train.metrics`, then those that other packages register (:func:`register_metric`)
through the entry point group :data:`ENTRY_POINT_GROUP`. This module imports no torch: the reports
read the declarations back from ``reports/sweep.json`` (:meth:`Metric.from_json`).
"""
from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

ENTRY_POINT_GROUP = "h2c.metrics"


@dataclass(frozen=True)
class Metric:
    key: str  # evaluate()'s key; the summaries are <key>_avg and <key>_bwt
    matrix: str  # its result matrix in metrics.json (R_<...>)
    label: str  # in tables and figures ("FDE")
    unit: str  # of the reported value, after ``scale`` ("m", "%")
    scale: float  # reported value = scale x result-matrix entry (MR: fraction -> percent)
    upper: float | None = None  # result-matrix entries lie in [0, upper] (None: [0, inf))
    table: str | None = None  # the paper's table number of its AVG/BWT table, if it has one
    description: str = ""
    #: (endpoints [N, K, 2] m, batch) -> [N] per-sample values (float, or bool for a miss); torch only
    per_sample: Callable[..., Any] | None = field(default=None, compare=False, repr=False)

    @property
    def summaries(self) -> tuple[str, str]:
        return f"{self.key}_avg", f"{self.key}_bwt"

    def to_json(self) -> dict[str, Any]:
        return {"key": self.key, "matrix": self.matrix, "label": self.label, "unit": self.unit, "scale": self.scale,
                "upper": self.upper, "table": self.table, "description": self.description}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Metric:
        return cls(**{k: data[k] for k in ("key", "matrix", "label", "unit", "scale", "upper", "table", "description")})


_REGISTRY: dict[str, Metric] = {}
_LOADED = False


def register_metric(metric: Metric) -> Metric:
    """Declare ``metric`` (its key and matrix unique); returns it."""
    if not metric.key.isidentifier() or not metric.matrix.startswith("R_"):
        raise ValueError(f"metric {metric.key!r}: expected an identifier key and a matrix name R_..., got "
                         f"{metric.matrix!r}")
    for other in _REGISTRY.values():
        if other.key != metric.key and other.matrix == metric.matrix:
            raise ValueError(f"metrics {other.key!r} and {metric.key!r} both write the matrix {metric.matrix}")
    _REGISTRY[metric.key] = metric
    return metric


def declared() -> tuple[Metric, ...]:
    """Every declared metric, built-in first (FDE, MR, MR 2 m), then the entry points' (loaded once)."""
    global _LOADED
    if not _LOADED:
        _LOADED = True
        importlib.import_module("pipeline.train.metrics")
        for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
            try:
                ep.load()
            except Exception as exc:
                raise ImportError(f"entry point {ep.name} = {ep.value!r} (group {ENTRY_POINT_GROUP}) failed to load: "
                                  f"{type(exc).__name__}: {exc}") from exc
    return tuple(_REGISTRY.values())


def summary_names(metrics: tuple[Metric, ...]) -> tuple[str, ...]:
    """The group-summary names of ``metrics``, in order: fde_avg, fde_bwt, mr_avg, ..."""
    return tuple(name for m in metrics for name in m.summaries)
