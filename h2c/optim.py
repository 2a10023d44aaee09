"""Adam, as torch's own functional update (``torch.optim.adam.adam``), without ``torch.optim.Optimizer``.

``torch.optim.Optimizer`` imports TorchDynamo the first time it adds a parameter group (its
``add_param_group`` is wrapped in ``torch._disable_dynamo``): about 1.4 s of CPU in every training
process, for a compiler that no run uses. This class keeps the same state, makes the same
``adam(...)`` call that ``torch.optim.Adam(params, lr=lr).step()`` makes with its defaults (so
the same numbers, byte for byte; a test checks it), and reads and writes the same
``state_dict`` layout.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from torch import Tensor
from torch.optim.adam import adam


class Adam:
    """Adam with torch's defaults (betas 0.9/0.999, eps 1e-8, no weight decay, no amsgrad)."""

    def __init__(self, params: Iterable[Tensor], *, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.params = list(params)
        self.lr, self.betas, self.eps = float(lr), (float(betas[0]), float(betas[1])), float(eps)
        #: Per parameter index: ``step`` (a CPU scalar tensor, as torch keeps it), ``exp_avg``, ``exp_avg_sq``.
        self.state: dict[int, dict[str, Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One update of every parameter that has a gradient (the others keep their state)."""
        params, grads, exp_avgs, exp_avg_sqs, steps = [], [], [], [], []
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            if p.grad.is_sparse:
                raise RuntimeError("Adam does not support sparse gradients")
            state = self.state.get(i)
            if state is None:  # torch's lazy initialisation: the step count lives on the CPU
                dtype = torch.float64 if torch.get_default_dtype() == torch.float64 else torch.float32
                state = self.state[i] = {
                    "step": torch.tensor(0.0, dtype=dtype, device="cpu"),
                    "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                }
            params.append(p)
            grads.append(p.grad)
            exp_avgs.append(state["exp_avg"])
            exp_avg_sqs.append(state["exp_avg_sq"])
            steps.append(state["step"])
        adam(
            params, grads, exp_avgs, exp_avg_sqs, [], steps,
            foreach=None, capturable=False, differentiable=False, fused=None,
            grad_scale=None, found_inf=None, has_complex=any(torch.is_complex(p) for p in params),
            decoupled_weight_decay=False, amsgrad=False, beta1=self.betas[0], beta2=self.betas[1],
            lr=self.lr, weight_decay=0.0, eps=self.eps, maximize=False,
        )

    def _group(self) -> dict[str, Any]:
        return {
            "lr": self.lr, "betas": self.betas, "eps": self.eps, "weight_decay": 0.0, "amsgrad": False,
            "maximize": False, "foreach": None, "capturable": False, "differentiable": False,
            "fused": None, "decoupled_weight_decay": False, "params": list(range(len(self.params))),
        }

    def state_dict(self) -> dict[str, Any]:
        """``torch.optim.Adam.state_dict``'s layout: ``{"state": {index: ...}, "param_groups": [...]}``."""
        return {"state": {i: dict(s) for i, s in self.state.items()}, "param_groups": [self._group()]}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a state written by :meth:`state_dict` or ``torch.optim.Adam.state_dict`` (copies its tensors)."""
        groups = state_dict["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.params):
            raise ValueError(
                f"optimizer state has {[len(g['params']) for g in groups]} parameters in its groups; "
                f"this model has one group of {len(self.params)}"
            )
        index = {pid: i for i, pid in enumerate(groups[0]["params"])}
        state = {}
        for pid, s in state_dict["state"].items():
            p = self.params[index[pid]]
            state[index[pid]] = {
                "step": s["step"].to(device="cpu", copy=True),
                "exp_avg": s["exp_avg"].to(dtype=p.dtype, device=p.device, copy=True),
                "exp_avg_sq": s["exp_avg_sq"].to(dtype=p.dtype, device=p.device, copy=True),
            }
        self.state = state
        self.lr, self.betas, self.eps = float(groups[0]["lr"]), tuple(groups[0]["betas"]), float(groups[0]["eps"])
