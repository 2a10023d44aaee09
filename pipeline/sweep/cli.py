"""``h2c-stage sweep``: the stale upstream stages by ``dvc repro``, then every stale training stage on Dask."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from pipeline.errors import clean_errors
from pipeline.params import load_params
from pipeline.sweep.engine import Driver, read_gpu_settings, run_upstream
from pipeline.sweep.stale import SweepError, load_stages, select, stale_names
from pipeline.sweep.view import SweepView, failure_table


@clean_errors
def main(
    address: Optional[str] = typer.Option(
        None, "--address", help="Scheduler of an existing Dask cluster (tcp://HOST:PORT) whose workers see this "
                                "repository at the same path (shared filesystem); default: a local cluster."),
    workers: int = typer.Option(os.cpu_count() or 1, "--workers", min=1,
                                help="Local cluster: worker processes (one run, one torch thread each)."),
    stages: Optional[list[str]] = typer.Option(
        None, "--stages", help="Only the stale training stages matching this glob (repeatable), e.g. 'train*-0'."),
    params: Path = typer.Option(Path("params.yaml"), "--params", help="Parameters file (dask.runs_per_gpu, train.device)."),
    worker_root: Optional[str] = typer.Option(
        None, "--worker-root", help="This repository's path on the workers (default: the same path as here)."),
    dry_run: bool = typer.Option(False, "--dry-run", help="List the stale stages and stop."),
) -> None:
    """Run every stale training stage at once on Dask workers and record each in dvc.lock.

    Afterwards `dvc repro` finds the runs up to date and runs only aggregate (the reports).
    """
    console = Console()
    root = Path.cwd()
    try:
        if not (root / "dvc.yaml").is_file():
            raise SweepError(f"{root}: no dvc.yaml here; run the sweep in the repository's root")
        if params.is_file():
            load_params(params)  # bounded (a YAML bomb is one line here; DVC's own reading of it is not)
        specs, upstream = load_stages(root)
        stale = stale_names(root)
        if dry_run:
            todo = [s for s in select(specs, stages) if s.name in stale]
            console.print(f"stale upstream: {', '.join(n for n in upstream if n in stale) or 'none'}", highlight=False)
            console.print(f"stale training stages ({len(todo)}): {', '.join(s.name for s in todo) or 'none'}",
                          highlight=False)
            return
        if any(n in stale for n in upstream):
            run_upstream(root, upstream, stale, echo=lambda m: console.print(m, highlight=False))
            stale = stale_names(root)
        todo = [s for s in select(specs, stages) if s.name in stale]
        if not todo:
            console.print("sweep: every training stage is up to date", highlight=False)
            return
        runs_per_gpu, use_gpu = read_gpu_settings(params)
        outcomes = _sweep(root, todo, address, workers, runs_per_gpu, use_gpu, worker_root, console)
    except SweepError as exc:
        console.print(f"[red]error:[/red] {exc}", highlight=False)
        raise typer.Exit(2)
    except KeyboardInterrupt:
        console.print("sweep: stopped (Ctrl-C); the runs that were running stopped with it and keep their "
                      "checkpoints, finished runs are in dvc.lock: rerun `h2c-stage sweep` to resume", highlight=False)
        raise typer.Exit(130) from None
    done = sum(o.state == "done" for o in outcomes.values())
    table = failure_table(outcomes)
    console.print(f"sweep: {done} of {len(outcomes)} run(s) done and committed to dvc.lock", highlight=False)
    if table is not None:
        if console.is_terminal:
            console.print(table)
        else:  # plain lines: whole paths and messages, for logs and CI
            for o in (o for o in outcomes.values() if o.state == "failed"):
                console.print(f"failed: {o.name}  log: {o.log}", highlight=False, soft_wrap=True)
                for line in o.error:
                    console.print(f"    {line}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)


def connect(address: str, timeout: float = 60.0):
    """A :class:`distributed.Client` of the scheduler at ``address``, or a :class:`SweepError` within about
    ``timeout`` seconds: refused, unreachable, or a server that accepts the connection and never answers
    (Dask's own ``timeout`` covers only the first two). The attempt runs in a daemon thread, so a server
    that never answers cannot keep the process alive."""
    import threading

    from distributed import Client

    result: dict[str, object] = {}

    def attempt() -> None:
        try:
            result["client"] = Client(address, timeout=timeout)
        except Exception as exc:  # noqa: BLE001 (reported below, in the caller's thread)
            result["error"] = exc

    thread = threading.Thread(target=attempt, name="dask-connect", daemon=True)
    thread.start()
    thread.join(timeout + 5)
    if "client" in result:
        return result["client"]
    if "error" in result:
        raise SweepError(f"--address {address}: cannot connect to a Dask scheduler "
                         f"({' '.join(str(result['error']).split())[:160]})")
    raise SweepError(f"--address {address}: no Dask scheduler answered within {timeout:.0f} s (the connection was "
                     "accepted, but nothing replied: is it a Dask scheduler's address?)")


def _sweep(root, todo, address, workers, runs_per_gpu, use_gpu, worker_root, console):
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    if address is None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        os.environ.setdefault("MKL_NUM_THREADS", "1")
        # workers may start processes (the runs); no statistical profiler beside the runs (it costs CPU)
        with dask.config.set({"distributed.worker.daemon": False, "distributed.worker.profile.enabled": False}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=":0")  # on 127.0.0.1, a free port
        client = Client(cluster)
    else:
        client = connect(address)
    try:
        info = client.scheduler_info(n_workers=-1) if "n_workers" in Client.scheduler_info.__code__.co_varnames \
            else client.scheduler_info()
        slots = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()) or 1
        gpus = sum(int((w.get("resources") or {}).get("GPU", 0)) for w in info.get("workers", {}).values())
        where = f"local cluster of {workers} worker(s)" if address is None else f"{address}: {len(info.get('workers', {}))} worker(s)"
        console.print(f"sweep: {len(todo)} stale run(s) on {where}, {slots} slot(s)"
                      + (f", {gpus} GPU(s) × {runs_per_gpu} run(s) each" if gpus and use_gpu else "")
                      + (f"; Dask dashboard {client.dashboard_link}" if client.dashboard_link else ""), highlight=False)
        view = SweepView(root, todo, slots, console)
        driver = Driver(client, root, todo, runs_per_gpu=runs_per_gpu, use_gpu=use_gpu, view=view,
                        worker_root=worker_root)
        view.sweep_id = driver.sweep_id
        with view:
            return driver.run()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
