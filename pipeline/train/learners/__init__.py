"""Baseline learners and the factory that builds any method of the study by name.

Every method is a :class:`h2c.interface.Learner` in its own small file, mammoth style; they
share the memory buffers of :mod:`h2c.buffers`. :func:`make_learner` is the one entry point:

=========== ==============================================================================
method      learner
=========== ==============================================================================
vanilla     :class:`~pipeline.train.learners.vanilla.Vanilla` (fine-tuning; also Joint's learner)
er          :class:`~pipeline.train.learners.er.ER` (reservoir replay of the task loss)
der         :class:`~pipeline.train.learners.der.DER` (replay of logits stored at insertion)
derpp       :class:`~pipeline.train.learners.derpp.DERPP` (DER + task loss on a second replay draw)
gss         :class:`~pipeline.train.learners.gss.GSS` (separation-buffer selection, mixed replay)
agem        :class:`~pipeline.train.learners.agem.AGEM` (task-based gradient projection)
h2c         :class:`h2c.learner.H2C` (separation + completion buffers)
h2c_sp_only H2C with the separation buffer only (it gets the whole memory)
h2c_cp_only H2C with the completion buffer only (it gets the whole memory)
=========== ==============================================================================

Joint is not a learner but a run mode of :mod:`pipeline.train.run` (Vanilla on the union of tasks).
"""
from __future__ import annotations

import torch
from torch import nn

from h2c.interface import Learner, LossFn
from h2c.learner import H2C
from pipeline.train.learners.agem import AGEM
from pipeline.train.learners.der import DER
from pipeline.train.learners.derpp import DERPP
from pipeline.train.learners.er import ER
from pipeline.train.learners.gss import GSS
from pipeline.train.learners.vanilla import Vanilla

#: Every method name :func:`make_learner` accepts.
METHODS: tuple[str, ...] = ("vanilla", "er", "der", "derpp", "gss", "agem", "h2c", "h2c_sp_only", "h2c_cp_only")
#: Methods without memory (their ``buffer_size`` is ignored).
MEMORY_FREE: frozenset[str] = frozenset({"vanilla"})
#: The settings (params.yaml ``methods.<method>``) each run method reads; Joint is Vanilla's run mode.
SETTINGS: dict[str, tuple[str, ...]] = {
    "vanilla": (),
    "joint": (),
    "er": ("replay_batch",),
    "der": ("alpha", "replay_batch"),
    "derpp": ("alpha", "beta", "replay_batch"),
    "gss": ("compare", "replay_batch"),
    "agem": ("replay_batch",),
    **{m: ("alpha", "beta", "compare", "replay_batch") for m in ("h2c", "h2c_sp_only", "h2c_cp_only")},
}
#: Methods whose memory admission compares against ``compare`` memory samples.
SCORED: frozenset[str] = frozenset({"gss", "h2c", "h2c_sp_only"})


def make_learner(
    method: str,
    model: nn.Module,
    loss_fn: LossFn,
    *,
    lr: float,
    generator: torch.Generator,
    buffer_size: int,
    alpha: float,
    beta: float,
    replay_batch: int,
    compare: int,
) -> Learner:
    """Build the learner of ``method`` around ``model`` (which it then owns, with its Adam optimiser).

    ``buffer_size`` is the method's total memory (H2C splits it equally over its two buffers);
    ``alpha``/``beta`` weight the replay terms (DER: alpha; DER++: alpha, beta; H2C: both);
    ``replay_batch`` is the number of memory samples replayed per step (A-GEM: the size of
    the reference sample); ``compare`` is B, the number of memory samples the separation
    score compares each new sample against (GSS, H2C).

    Raises ValueError for an unknown method (listing the known ones) and for a non-positive
    ``buffer_size`` (or ``replay_batch``/``compare``) of a method that needs it.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known methods: {', '.join(METHODS)}")
    common = {"lr": lr, "generator": generator}
    if method in MEMORY_FREE:
        return Vanilla(model, loss_fn, **common)
    needed = {"buffer_size": buffer_size, "replay_batch": replay_batch}
    if method in SCORED:
        needed["compare"] = compare
    for key, value in needed.items():
        if value <= 0:
            raise ValueError(f"method {method!r} needs a positive {key}, got {value}")
    memory = {"buffer_size": buffer_size, "replay_batch": replay_batch}
    if method == "er":
        return ER(model, loss_fn, **common, **memory)
    if method == "der":
        return DER(model, loss_fn, **common, **memory, alpha=alpha)
    if method == "derpp":
        return DERPP(model, loss_fn, **common, **memory, alpha=alpha, beta=beta)
    if method == "agem":
        return AGEM(model, loss_fn, **common, **memory)
    if method == "gss":
        return GSS(model, loss_fn, **common, **memory, compare=compare)
    return H2C(
        model,
        loss_fn,
        **common,
        **memory,
        alpha=alpha,
        beta=beta,
        compare=compare,
        use_separation=method != "h2c_cp_only",
        use_completion=method != "h2c_sp_only",
    )
