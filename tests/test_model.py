"""Tests of the heatmap predictor, its focal loss and the NMS endpoint decoder."""
from __future__ import annotations

import math

import pytest
import torch
from torch.func import functional_call, grad, vmap

from pipeline.train.model import (
    HEATMAP_H,
    HEATMAP_W,
    HeatmapPredictor,
    ModelConfig,
    cell_centres,
    cells_to_metres,
    count_parameters,
    decode_endpoints,
    focal_loss,
    metres_to_cells,
    resolve_device,
    task_loss,
)
from pipeline.params import ParamsError

C, A, T, F = 5, 4, 10, 9
SMALL = ModelConfig(channels=4, depth=2, agent_hidden=16, groups=2)


def make_batch(n: int, res: float = 1.0, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    h, w = round(87 / res), round(46 / res)
    valid = torch.rand(n, A, T, generator=g) > 0.3
    valid[:, 0] = True  # the target is always observed
    return {
        "raster": torch.randint(0, 256, (n, C, h, w), dtype=torch.uint8, generator=g),
        "agents": torch.randn(n, A, T, F, generator=g) * 3,
        "agents_valid": valid,
        "target": torch.stack([torch.rand(n, generator=g) * 10 - 5, torch.rand(n, generator=g) * 40], dim=1),
    }


# -- grid -------------------------------------------------------------------------------------------
def test_cell_centre_metre_mapping() -> None:
    xs, ys = cell_centres()
    assert xs.shape == (HEATMAP_W,) == (92,) and ys.shape == (HEATMAP_H,) == (174,)
    assert xs[0] == -22.75 and xs[-1] == 22.75 and ys[0] == -11.75 and ys[-1] == 74.75
    xy = cells_to_metres(torch.tensor([0, 24, 173]), torch.tensor([0, 46, 91]))
    assert torch.equal(xy, torch.tensor([[-22.75, -11.75], [0.25, 0.25], [22.75, 74.75]]))
    row, col = metres_to_cells(torch.tensor([[0.1, 0.4], [-23.0, -12.0], [22.99, 74.99], [100.0, -50.0]]))
    assert row.tolist() == [24, 0, 173, 0] and col.tolist() == [46, 0, 91, 91]
    # round trip: a cell centre maps back to its own cell
    r, c = torch.meshgrid(torch.arange(HEATMAP_H), torch.arange(HEATMAP_W), indexing="ij")
    r2, c2 = metres_to_cells(cells_to_metres(r, c))
    assert torch.equal(r2, r) and torch.equal(c2, c)


# -- decoding ---------------------------------------------------------------------------------------
def test_nms_six_separated_peaks_first_is_argmax() -> None:
    xs, ys = cell_centres()
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    heat = torch.full((HEATMAP_H, HEATMAP_W), -10.0)
    # a smooth blob at (0.25, 20.25) with ripples: many local maxima within 1.5 m of its top
    d2 = (xx - 0.25) ** 2 + (yy - 20.25) ** 2
    blob = 8.0 * torch.exp(-d2 / (2 * 1.0**2)) + 0.3 * torch.cos(6 * xx) * torch.cos(6 * yy) * (d2 < 2.0)
    heat = torch.maximum(heat, torch.where(d2 <= 1.5**2, blob, torch.tensor(-10.0)))
    peaks = [(-10.25, 5.25), (10.25, 5.25), (-6.25, 40.25), (6.25, 40.25), (0.25, 60.25)]
    for i, (px, py) in enumerate(peaks):
        heat = torch.maximum(heat, 5.0 - i * 0.1 - ((xx - px) ** 2 + (yy - py) ** 2))
    top = torch.argmax(heat)
    ends = decode_endpoints(heat[None], k=6, window=7)[0]
    assert ends.shape == (6, 2)
    first = cells_to_metres(top // HEATMAP_W, top % HEATMAP_W)
    assert torch.equal(ends[0], first)  # exactly the argmax cell centre: no 1.5 m offset
    dist = torch.cdist(ends, ends) + torch.eye(6) * 1e3
    assert dist.min() >= 3.5
    assert {tuple(e) for e in ends[1:].tolist()} == set(peaks)


def test_nms_suppresses_exact_window_and_is_batched() -> None:
    heat = torch.zeros(2, HEATMAP_H, HEATMAP_W)
    heat[0, 50, 40], heat[0, 50, 43], heat[0, 50, 44] = 3.0, 2.0, 1.0  # 43 is inside the 7-window of 40
    heat[1, 10, 10], heat[1, 14, 10] = 1.0, 0.5  # 4 cells away: outside the window
    ends = decode_endpoints(heat, k=2)
    assert ends[0].tolist() == cells_to_metres(torch.tensor([50, 50]), torch.tensor([40, 44])).tolist()
    assert ends[1].tolist() == cells_to_metres(torch.tensor([10, 14]), torch.tensor([10, 10])).tolist()
    with pytest.raises(ValueError):
        decode_endpoints(heat, window=6)


# -- loss -------------------------------------------------------------------------------------------
def peaked_logits(xy: tuple[float, float], height: float = 8.0) -> torch.Tensor:
    xs, ys = cell_centres()
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    return (height * torch.exp(-((xx - xy[0]) ** 2 + (yy - xy[1]) ** 2) / (2 * 0.6**2)) - 6.0)[None]


def test_focal_loss_minimised_at_label() -> None:
    label = torch.tensor([[1.3, 17.6]])
    at_label = focal_loss(peaked_logits((1.25, 17.75)), label)
    elsewhere = [focal_loss(peaked_logits(p), label) for p in [(3.25, 17.75), (1.25, 21.25), (-10.0, 50.0)]]
    assert at_label.shape == (1,)
    assert all(at_label < e for e in elsewhere)
    assert torch.isfinite(focal_loss(torch.full((1, HEATMAP_H, HEATMAP_W), 200.0), label)).all()
    assert torch.isfinite(focal_loss(torch.full((1, HEATMAP_H, HEATMAP_W), -200.0), label)).all()


def test_task_loss_is_per_sample() -> None:
    batch = make_batch(3)
    logits = torch.randn(3, HEATMAP_H, HEATMAP_W)
    loss = task_loss(logits, batch)
    assert loss.shape == (3,)
    assert torch.allclose(loss[1], focal_loss(logits[1:2], batch["target"][1:2])[0])


# -- model ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("res", [1.0, 2.0])
def test_output_shape_dtype(res: float) -> None:
    torch.manual_seed(0)
    model = HeatmapPredictor(ModelConfig(), C)
    out = model(make_batch(2, res))
    assert out.shape == (2, 174, 92) and out.dtype == torch.float32 and torch.isfinite(out).all()
    assert count_parameters(model) > 0


def test_config_from_params_and_device() -> None:
    cfg = ModelConfig.from_params({"model": {"channels": 8, "depth": 3, "agent_hidden": 64, "groups": 4}})
    assert cfg == ModelConfig()
    with pytest.raises(ParamsError, match="model.chanels"):
        ModelConfig.from_params({"model": {"chanels": 8}})
    with pytest.raises(ParamsError, match=r"p.yaml: model: groups \(4\) must divide channels \(6\)"):
        ModelConfig.from_params({"model": {"channels": 6, "groups": 4}}, "p.yaml")
    with pytest.raises(ValueError, match="groups"):  # built in code: pydantic's ValidationError
        ModelConfig(channels=6, groups=4)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_vmap_per_sample_grads_equal_loop() -> None:
    torch.manual_seed(0)
    model = HeatmapPredictor(SMALL, C)
    batch = make_batch(3)
    params = {k: v.detach() for k, v in model.named_parameters()}
    buffers = dict(model.named_buffers())

    def loss_one(p: dict[str, torch.Tensor], sample: dict[str, torch.Tensor]) -> torch.Tensor:
        one = {k: v.unsqueeze(0) for k, v in sample.items()}
        return task_loss(functional_call(model, (p, buffers), (one,)), one)[0]

    per_sample = vmap(grad(loss_one), in_dims=(None, 0))(params, batch)
    for i in range(3):
        model.zero_grad()
        one = {k: v[i : i + 1] for k, v in batch.items()}
        task_loss(model(one), one)[0].backward()
        for name, p in model.named_parameters():
            assert torch.allclose(per_sample[name][i], p.grad, rtol=1e-4, atol=1e-6), name


def test_overfits_tiny_batch() -> None:
    torch.manual_seed(0)
    model = HeatmapPredictor(SMALL, C)
    batch = make_batch(2, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        loss = task_loss(model(batch), batch).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.5 * losses[0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda() -> None:
    model = HeatmapPredictor(ModelConfig(), C).to("cuda")
    batch = {k: v.cuda() for k, v in make_batch(2).items()}
    logits = model(batch)
    task_loss(logits, batch).sum().backward()
    assert decode_endpoints(logits).device.type == "cuda"
