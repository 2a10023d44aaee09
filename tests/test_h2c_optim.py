"""h2c.optim.Adam is torch.optim.Adam's update without torch.optim.Optimizer (and TorchDynamo's import)."""
from __future__ import annotations

import copy
import subprocess
import sys

import torch
from torch import nn

from h2c.optim import Adam


def _model(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(5, 7), nn.Tanh(), nn.Linear(7, 3), nn.Linear(3, 2))


def _train(model: nn.Module, opt, steps: int, *, skip_last: bool = False) -> None:
    g = torch.Generator().manual_seed(1)
    for i in range(steps):
        x = torch.randn(11, 5, generator=g)
        opt.zero_grad(set_to_none=True)
        out = model(x) if not (skip_last and i % 3 == 0) else model[:3](x)  # some steps leave the last layer's grad None
        out.square().mean().backward()
        opt.step()


def test_same_bytes_as_torch_adam_including_params_without_grad() -> None:
    a, b = _model(0), _model(0)
    _train(a, torch.optim.Adam(a.parameters(), lr=3e-3), 25, skip_last=True)
    _train(b, Adam(b.parameters(), lr=3e-3), 25, skip_last=True)
    for (name, pa), pb in zip(a.named_parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb), name
        assert pa.detach().numpy().tobytes() == pb.detach().numpy().tobytes(), name


def test_state_dict_round_trips_with_torch_adam() -> None:
    """A state written by either loads into the other, and training on from it gives the same bytes."""
    ref, ours = _model(2), _model(2)
    opt_ref, opt_ours = torch.optim.Adam(ref.parameters(), lr=1e-2), Adam(ours.parameters(), lr=1e-2)
    _train(ref, opt_ref, 7)
    _train(ours, opt_ours, 7)
    swapped_ref, swapped_ours = _model(9), _model(9)
    swapped_ref.load_state_dict(ref.state_dict())
    swapped_ours.load_state_dict(ours.state_dict())
    into_torch = torch.optim.Adam(swapped_ref.parameters(), lr=1e-2)
    into_torch.load_state_dict(copy.deepcopy(opt_ours.state_dict()))  # as through a checkpoint file
    into_ours = Adam(swapped_ours.parameters(), lr=1e-2)
    into_ours.load_state_dict(copy.deepcopy(opt_ref.state_dict()))
    for m, o in ((ref, opt_ref), (ours, opt_ours), (swapped_ref, into_torch), (swapped_ours, into_ours)):
        _train(m, o, 5)
    for p in (ours, swapped_ref, swapped_ours):
        for pa, pb in zip(ref.parameters(), p.parameters(), strict=True):
            assert torch.equal(pa, pb)


def test_a_learner_step_does_not_import_torchdynamo() -> None:
    code = (
        "import sys, torch\n"
        "from h2c.interface import Learner\n"
        "m = torch.nn.Linear(3, 1)\n"
        "l = Learner(m, lambda out, b: out.squeeze(1), lr=1e-3, generator=torch.Generator())\n"
        "l._sgd_step(m(torch.ones(2, 3)).sum())\n"
        "assert 'torch._dynamo' not in sys.modules, 'torch._dynamo was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
