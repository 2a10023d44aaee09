"""The learners of the study, one small file per method (mammoth style), and the lookup by name.

Every method is an :class:`h2c.interface.Learner` that registers itself in its own file
(:func:`pipeline.train.learners.registry.register`); they share the memory buffers of
:mod:`h2c.buffers`. Methods of other packages join through the entry point group
``h2c.methods`` (README, "Add your own method"). ``h2c-report methods`` lists them all.
Joint is Vanilla registered as a run mode: trained on the union of the tasks seen so far.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from h2c.interface import Learner, LossFn
from pipeline.train.learners.registry import ENTRY_POINT_GROUP, Method, Setting, get_method, methods, register

__all__ = ["ENTRY_POINT_GROUP", "Method", "Setting", "get_method", "make_learner", "methods", "register"]


def make_learner(method: str, model: nn.Module, loss_fn: LossFn, *, lr: float, generator: torch.Generator,
                 buffer_size: int, settings: dict[str, Any]) -> Learner:
    """Build the learner of ``method`` around ``model`` (which it then owns, with its Adam optimiser).

    ``buffer_size`` is the method's total memory (ignored by memory-free methods; H2C splits it
    over its two buffers); ``settings`` are the method's own (params.yaml ``methods.<method>``).
    Raises ValueError for an unknown method (listing the known ones), settings other than the
    declared ones or out of range, and a non-positive ``buffer_size`` of a method with memory.
    """
    return get_method(method).build(model, loss_fn, lr=lr, generator=generator, buffer_size=buffer_size,
                                    settings=settings)
