"""H2C method core (torch only, no file I/O): buffers, per-sample gradients, replay loss, learner."""
from h2c.buffers import CompletionBuffer, MemoryBuffer, ReservoirBuffer, SeparationBuffer, separation_scores
from h2c.grads import PerSampleGrads, flat_grad, per_sample_grads, per_sample_grads_reference, sample_grads, write_grad
from h2c.learner import H2C
from h2c.loss import LOGITS_INIT, distillation_error, replay_loss

__all__ = [
    "H2C",
    "LOGITS_INIT",
    "CompletionBuffer",
    "MemoryBuffer",
    "PerSampleGrads",
    "ReservoirBuffer",
    "SeparationBuffer",
    "distillation_error",
    "flat_grad",
    "per_sample_grads",
    "per_sample_grads_reference",
    "replay_loss",
    "sample_grads",
    "separation_scores",
    "write_grad",
]
