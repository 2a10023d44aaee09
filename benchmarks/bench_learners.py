"""Step time of every learner relative to Vanilla, and the cost of one separation-buffer scoring.

All learners start from the same initialisation (the params ``model:`` predictor, raster shape
of ``preprocess``) and are fed the same random batches of the contract's shapes, batch
``train.batch_size``, with full buffers (filled by observing batches, or by ``end_task`` for
A-GEM) before timing. Steps are timed in rounds: each round runs one step of every method in a
freshly shuffled order (interleaved, so machine-load drift hits all methods alike), after
``--warmup`` untimed rounds; the table shows the median over ``--steps`` rounds and the ratio
to Vanilla's median, both of wall time and of process CPU time (the latter is less sensitive
to other processes on a shared machine; on CUDA only wall time is meaningful). "scoring" is one separation score computation as the learners do it: the Gram matrix of the
per-sample task-loss gradients (``h2c.grads.sample_grads``, one batched forward and backward) of
``batch_size`` new and B = ``train.compare`` memory samples, plus
``h2c.buffers.separation_scores_from_gram``. Targets (step time / Vanilla): DER <= 1.6, A-GEM <= 2.0,
GSS <= 2.2, H2C <= 3.0, scoring <= 1.8 (issue 14).

    python benchmarks/bench_learners.py                       # CPU, 1 thread
    python benchmarks/bench_learners.py --device cuda --steps 200
    python benchmarks/bench_learners.py --methods vanilla --raster-resolution 1.0   # the paper profile's raster
"""
from __future__ import annotations

import copy
import random
import statistics
import time
from pathlib import Path

import torch
import typer
from rich.console import Console
from rich.table import Table

from h2c.buffers import separation_scores_from_gram
from h2c.grads import sample_grads
from h2c.interface import Batch, Learner, concat
from pipeline.train.learners import get_method, make_learner
from pipeline.train.model import HeatmapPredictor, ModelConfig, resolve_device, task_loss
from pipeline.params import get, load_params
from pipeline.data.raster import patch_shape

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_METHODS = "vanilla,er,der,derpp,agem,gss,h2c"


def random_batch(n: int, start: int, shape: tuple[int, int, int], agents: int, g: torch.Generator) -> Batch:
    """A batch of the contract's keys and shapes with plausible values."""
    c, h, w = shape
    future = torch.cumsum(torch.rand(n, 30, 2, generator=g) * torch.tensor([0.4, 1.2]) - torch.tensor([0.2, 0.0]), 1)
    return {
        "raster": (torch.rand(n, c, h, w, generator=g) < 0.3).to(torch.uint8) * 255,
        "agents": torch.randn(n, agents, 10, 9, generator=g),
        "agents_valid": torch.rand(n, agents, 10, generator=g) > 0.2,
        "target": future[:, -1].clone(),
        "future": future,
        "speed_final": torch.rand(n, generator=g) * 12,
        "heading_final": torch.full((n,), torch.pi / 2),
        "sample_id": torch.arange(start, start + n, dtype=torch.long),
    }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(
    params: Path = typer.Option(ROOT / "params.yaml", "--params"),
    methods: str = typer.Option(DEFAULT_METHODS, "--methods", help="Comma-separated; vanilla is always included."),
    buffer_size: int = typer.Option(200, "--buffer-size", help="Total memory per method (filled before timing)."),
    steps: int = typer.Option(40, "--steps", help="Timed rounds (one step of every method each)."),
    warmup: int = typer.Option(5, "--warmup", help="Untimed rounds after the buffers are full."),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda | auto."),
    raster_resolution: float = typer.Option(0.0, "--raster-resolution", help="m/pixel (default: params "
                                            "preprocess.raster_resolution); 1.0 gives the paper profile's step cost."),
    threads: int = typer.Option(1, "--threads", help="torch CPU threads (2 on a busy 2-core machine: OpenMP spin-waits dominate)."),
    onednn: bool = typer.Option(False, "--onednn/--no-onednn", help="oneDNN convolutions (the runs train without: "
                                "pipeline.train.run.deterministic)."),
) -> None:
    """Print the table of median step times and ratios to Vanilla."""
    torch.set_num_threads(threads)
    torch.backends.mkldnn.enabled = onednn
    p = load_params(params)
    lr, bs, compare = float(get(p, "train.lr")), int(get(p, "train.batch_size")), int(get(p, "methods.h2c.compare"))
    model_cfg = ModelConfig.from_params(p) if "model" in p else ModelConfig()
    shape = patch_shape(raster_resolution or float(get(p, "preprocess.raster_resolution")))
    agents = int(get(p, "preprocess.max_agents"))
    dev = resolve_device(device)
    names = ["vanilla", *[m for m in methods.split(",") if m and m != "vanilla"]]
    g = torch.Generator().manual_seed(0)
    pool = [{k: v.to(dev) for k, v in random_batch(bs, i * bs, shape, agents, g).items()} for i in range(32)]

    torch.manual_seed(0)
    model = HeatmapPredictor(model_cfg, shape[0]).to(dev)
    learners: dict[str, Learner] = {}
    for name in names:
        settings = get_method(name).parse_settings((p.get("methods") or {}).get(name), str(params))  # params.yaml's
        learners[name] = make_learner(name, copy.deepcopy(model), task_loss, lr=lr, generator=torch.Generator().manual_seed(1),
                                      buffer_size=buffer_size, settings=settings)
    console = Console()
    console.print(f"filling buffers of {buffer_size} ({len(names)} methods, device {dev}, {threads} threads) ...")
    fill_steps = -(-buffer_size // bs) + 1  # H2C halves its memory; reservoir buffers fill in order
    for name, learner in learners.items():
        if learner.task_based:
            learner.end_task(random_batch(buffer_size, 10**6, shape, agents, g))
        elif name != "vanilla":
            for i in range(fill_steps):
                learner.observe(pool[i % len(pool)])
    times: dict[str, list[float]] = {name: [] for name in [*names, "scoring"]}
    cpu: dict[str, list[float]] = {name: [] for name in [*names, "scoring"]}
    scorer = learners["vanilla"].model
    memory = random_batch(compare, 2 * 10**6, shape, agents, g)
    order = [*names, "scoring"]
    for r in range(warmup + steps):
        batch = pool[r % len(pool)]
        random.Random(r).shuffle(order)
        for name in order:
            _sync(dev)
            t0, c0 = time.perf_counter(), time.process_time()
            if name == "scoring":
                scored = concat(batch, {k: v.to(dev) for k, v in memory.items()})
                g = sample_grads(scorer, scored, lambda logits: task_loss(logits, scored), gram=True)
                separation_scores_from_gram(g.gram, bs)
            else:
                learners[name].observe(batch)
            _sync(dev)
            if r >= warmup:
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
    base, cpu_base = statistics.median(times["vanilla"]), statistics.median(cpu["vanilla"])
    table = Table(title=f"learner step time, batch {bs}, full buffers of {buffer_size}, median of {steps} ({dev})")
    for column in ("method", "wall (ms)", "x Vanilla", "process CPU (ms)", "x Vanilla (CPU)"):
        table.add_column(column, justify="right")
    for name in [*names, "scoring"]:
        med, cpu_med = statistics.median(times[name]), statistics.median(cpu[name])
        label = name if name != "scoring" else f"scoring ({bs} new + B={compare})"
        table.add_row(label, f"{1e3 * med:.1f}", f"{med / base:.2f}", f"{1e3 * cpu_med:.1f}", f"{cpu_med / cpu_base:.2f}")
    console.print(table)


if __name__ == "__main__":
    typer.run(main)
