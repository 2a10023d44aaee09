"""Per-sample gradients with torch.func against per-sample backward passes."""
from __future__ import annotations

import pytest
import torch
from torch import Tensor, nn

from h2c.grads import flat_grad, per_sample_grads, trainable, write_grad

N, C, H, W, A, T, F = 5, 3, 12, 8, 4, 10, 9
OUT = (10, 6)  # small heatmap for speed; the code is shape-agnostic


class Tiny(nn.Module):
    """Conv on the raster + linear on the agents -> logits [N, *OUT]; one frozen parameter and one buffer."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(C, 2, 3, padding=1)
        self.head = nn.Linear(2 * H * W + A * T * F, OUT[0] * OUT[1])
        self.frozen = nn.Parameter(torch.tensor(0.5), requires_grad=False)
        self.register_buffer("scale", torch.tensor(1.0 / 255))

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        feat = torch.tanh(self.conv(batch["raster"].float() * self.scale)).flatten(1)
        agents = (batch["agents"] * batch["agents_valid"].unsqueeze(-1)).flatten(1)
        return self.frozen * self.head(torch.cat([feat, agents], 1)).reshape(-1, *OUT)


def task_loss(logits: Tensor, batch: dict[str, Tensor]) -> Tensor:
    flat = logits.flatten(1)
    return (flat.mean(1) - batch["target"][:, 0]).square() + 0.1 * flat.square().mean(1) + flat.max(1).values


def fake_batch(n: int, seed: int) -> dict[str, Tensor]:
    g = torch.Generator().manual_seed(seed)
    future = torch.randn(n, 30, 2, generator=g) * 10
    return {
        "raster": torch.randint(0, 256, (n, C, H, W), generator=g, dtype=torch.uint8),
        "agents": torch.randn(n, A, T, F, generator=g),
        "agents_valid": torch.rand(n, A, T, generator=g) > 0.3,
        "target": future[:, -1].clone(),
        "future": future,
        "speed_final": torch.rand(n, generator=g) * 15,
        "heading_final": torch.rand(n, generator=g) * 6 - 3,
        "sample_id": torch.arange(seed * 100, seed * 100 + n, dtype=torch.long),
    }


def loop_grads(model: nn.Module, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    grads, losses = [], []
    for i in range(N):
        model.zero_grad(set_to_none=True)
        one = {k: v[i : i + 1] for k, v in batch.items()}
        loss = task_loss(model(one), one).sum()
        loss.backward()
        grads.append(flat_grad(model))
        losses.append(loss.detach())
    return torch.stack(grads), torch.stack(losses)


def test_vmap_grads_equal_per_sample_backward() -> None:
    torch.manual_seed(0)
    model, batch = Tiny(), fake_batch(N, 1)
    got = per_sample_grads(model, task_loss, batch)
    P = sum(p.numel() for p in model.parameters() if p.requires_grad)
    assert got.grads.shape == (N, P) and got.losses.shape == (N,) and got.logits.shape == (N, *OUT)
    want_g, want_l = loop_grads(model, batch)
    assert torch.allclose(got.grads, want_g, atol=1e-6, rtol=1e-5)
    assert torch.allclose(got.losses, want_l, atol=1e-6)
    assert torch.allclose(got.logits, model(batch).detach(), atol=1e-6)
    assert not got.grads.requires_grad


def test_per_sample_grads_builds_no_graph_on_the_model() -> None:
    model = Tiny()
    per_sample_grads(model, task_loss, fake_batch(3, 2))
    assert all(p.grad is None for p in model.parameters())


def test_weighted_sum_of_per_sample_grads_is_the_autograd_gradient() -> None:
    torch.manual_seed(1)
    model, batch = Tiny(), fake_batch(N, 3)
    w = torch.tensor([0.1, 0.2, 0.3, 0.0, 1.5])
    fused = w @ per_sample_grads(model, task_loss, batch).grads
    model.zero_grad()
    (w * task_loss(model(batch), batch)).sum().backward()
    assert torch.allclose(fused, flat_grad(model), atol=1e-6, rtol=1e-5)


def test_write_grad_round_trip_and_size_check() -> None:
    model = Tiny()
    P = sum(p.numel() for p in trainable(model).values())
    flat = torch.randn(P)
    write_grad(model, flat)
    assert torch.equal(flat_grad(model), flat)
    assert model.frozen.grad is None
    with pytest.raises(ValueError, match="trainable"):
        write_grad(model, torch.zeros(P + 1))
