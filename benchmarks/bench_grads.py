"""Cost of per-sample gradients (torch.func) and of the H2C fused step, relative to one Vanilla step.

One process, fixed random batches of the contract's shapes (7 raster channels, 87 x 46 raster,
12 agents, T = 10, F = 9), the real ``HeatmapPredictor`` (params ``model:`` defaults). Cases:

* ``vanilla``   batch-8 forward + backward + Adam step (the unit: every ratio is ``/ vanilla``)
* ``fb16``, ``fb24``  ordinary batched forward + backward of the summed task loss on 16 / 24 samples
* ``ps16``, ``ps24``  ``h2c.grads.per_sample_grads`` on 16 / 24 samples (task loss)
* ``scoring``   one separation-buffer scoring: per-sample grads of 8 new + 8 memory samples + scores
* ``h2c``       ``H2C.observe`` (fused step) with full buffers: [8 new; 8 M_sp; 8 M_cp]

Cases run in rounds, each round one repetition of every case in a freshly shuffled order
(interleaved, so load drift on a shared machine hits all alike), after ``--warmup`` rounds; the
table gives the median wall time and median process CPU time per case and their ratios to
``vanilla``. Targets: scoring <= 1.5, h2c <= 3.5.

    OMP_NUM_THREADS=1 python benchmarks/bench_grads.py --threads 1
    python benchmarks/bench_grads.py --threads 2 --rounds 30
"""
from __future__ import annotations

import argparse
import copy
import random
import statistics
import time
from collections.abc import Callable

import torch

from h2c.buffers import separation_scores
from h2c.grads import per_sample_grads
from h2c.learner import H2C
from h2c.loss import LOGITS_INIT
from h2c.interface import Batch, concat
from pipeline.train.model import HeatmapPredictor, ModelConfig, count_parameters, task_loss

C, H, W, A, T, F = 7, 87, 46, 12, 10, 9


def random_batch(n: int, start: int, g: torch.Generator) -> Batch:
    future = torch.cumsum(torch.rand(n, 30, 2, generator=g) * torch.tensor([0.4, 1.2]) - torch.tensor([0.2, 0.0]), 1)
    valid = torch.rand(n, A, T, generator=g) > 0.3
    valid[:, 0] = True
    return {
        "raster": (torch.rand(n, C, H, W, generator=g) < 0.3).to(torch.uint8) * 255,
        "agents": torch.randn(n, A, T, F, generator=g) * 3,
        "agents_valid": valid,
        "target": future[:, -1].clone(),
        "future": future,
        "speed_final": torch.rand(n, generator=g) * 15,
        "heading_final": torch.rand(n, generator=g) * 6 - 3,
        "sample_id": torch.arange(start, start + n, dtype=torch.long),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--cases", default="vanilla,fb16,fb24,ps16,ps24,scoring,h2c")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(args.seed)
    torch.manual_seed(args.seed)
    model = HeatmapPredictor(ModelConfig(), C)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, params {count_parameters(model)}")

    b8 = random_batch(8, 0, g)
    b16 = random_batch(16, 100, g)
    with torch.no_grad():
        init = model(b16)
    mem8 = {**random_batch(8, 200, g), LOGITS_INIT: init[:8].clone()}
    scored24 = concat(b8, mem8, {**mem8, "sample_id": mem8["sample_id"] + 50}, keys=list(b8))
    b24 = random_batch(24, 300, g)

    vanilla_model = copy.deepcopy(model)
    opt = torch.optim.Adam(vanilla_model.parameters(), lr=1e-3)

    def vanilla() -> None:
        loss = task_loss(vanilla_model(b8), b8).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def fwd_bwd(batch: Batch) -> Callable[[], None]:
        def run() -> None:
            model.zero_grad(set_to_none=True)
            task_loss(model(batch), batch).sum().backward()

        return run

    def scoring() -> None:
        new = per_sample_grads(model, task_loss, b8).grads
        mem = per_sample_grads(model, task_loss, mem8).grads
        separation_scores(new, mem)

    def scoring_fused() -> None:
        g16 = per_sample_grads(model, task_loss, concat(b8, mem8, keys=list(b8))).grads
        separation_scores(g16[:8], g16[8:])

    learner = H2C(copy.deepcopy(model), task_loss, lr=1e-3, generator=torch.Generator().manual_seed(1), buffer_size=32)
    for i in range(4):  # fill both buffers (16 each)
        learner.observe(random_batch(8, 1000 + 8 * i, g))
    stream = [random_batch(8, 2000 + 8 * i, g) for i in range(4)]
    counter = [0]

    def h2c_step() -> None:
        learner.observe(stream[counter[0] % len(stream)])
        counter[0] += 1

    all_cases: dict[str, Callable[[], None]] = {
        "vanilla": vanilla,
        "fb16": fwd_bwd(b16),
        "fb24": fwd_bwd(b24),
        "ps16": lambda: per_sample_grads(model, task_loss, b16),
        "ps24": lambda: per_sample_grads(model, task_loss, scored24),
        "scoring": scoring,
        "scoring1": scoring_fused,
        "h2c": h2c_step,
    }
    names = [c for c in args.cases.split(",") if c]
    if "vanilla" not in names:
        names.insert(0, "vanilla")
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    rng = random.Random(args.seed)
    for r in range(args.warmup + args.rounds):
        order = names[:]
        rng.shuffle(order)
        for name in order:
            c0, t0 = time.process_time(), time.perf_counter()
            all_cases[name]()
            t1, c1 = time.perf_counter(), time.process_time()
            if r >= args.warmup:
                wall[name].append(t1 - t0)
                cpu[name].append(c1 - c0)
    med_w = {n: statistics.median(v) for n, v in wall.items()}
    med_c = {n: statistics.median(v) for n, v in cpu.items()}
    print(f"{'case':10s} {'wall ms':>9s} {'x vanilla':>9s} {'cpu ms':>9s} {'x vanilla':>9s}")
    for n in names:
        print(
            f"{n:10s} {1e3 * med_w[n]:9.1f} {med_w[n] / med_w['vanilla']:9.2f} "
            f"{1e3 * med_c[n]:9.1f} {med_c[n] / med_c['vanilla']:9.2f}"
        )
    for a, b in (("ps16", "fb16"), ("ps24", "fb24")):
        if a in med_w and b in med_w:
            print(f"{a}/{b}: wall {med_w[a] / med_w[b]:.2f}, cpu {med_c[a] / med_c[b]:.2f}")


if __name__ == "__main__":
    main()
