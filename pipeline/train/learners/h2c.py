"""H2C (:class:`h2c.learner.H2C`, the core module) and its two ablations, registered for the study."""
from __future__ import annotations

from typing import Any

from torch import nn

from h2c.interface import LossFn
from h2c.learner import H2C
from pipeline.train.learners.registry import ALPHA, BETA, COMPARE, REPLAY_BATCH, register

SETTINGS = (ALPHA, BETA, COMPARE, REPLAY_BATCH)
register("h2c", label="H2C", settings=SETTINGS)(H2C)


@register("h2c_sp_only", label="H2C (M_sp only)", settings=SETTINGS)
def separation_only(model: nn.Module, loss_fn: LossFn, **kwargs: Any) -> H2C:
    """H2C with the separation buffer only (it gets the whole memory)."""
    return H2C(model, loss_fn, use_completion=False, **kwargs)


@register("h2c_cp_only", label="H2C (M_cp only)", settings=SETTINGS)
def completion_only(model: nn.Module, loss_fn: LossFn, **kwargs: Any) -> H2C:
    """H2C with the completion buffer only (it gets the whole memory)."""
    return H2C(model, loss_fn, use_separation=False, **kwargs)
