"""The stages' environment (pipeline.runenv): what a stage inherits does not change its speed or its numbers.

* stage_env drops allocator settings and pins threads and numeric code paths, whatever the caller set;
* a stage started as a program re-executes itself into that environment before numpy/torch load;
* the sweep's own code path (run_stage on a Dask worker with Dask's defaults, nanny included) gives
  the stage that environment, not the worker's MALLOC_TRIM_THRESHOLD_;
* simulated tracks and samples are byte-identical with every dispatchable numpy CPU feature off and
  with the machine's defaults, and whatever OpenBLAS kernel the caller asks for;
* a tiny training run gives identical metrics.json whatever ATEN_CPU_CAPABILITY the caller sets.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from tiny_pipeline import tiny_params

from pipeline import runenv

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("DR_USA_Intersection_MA", "DR_CHN_Merging_ZS0")  # ZS0: the file that differed between CPUs
ALL_NUMPY_FEATURES_OFF = "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
pinnable = pytest.mark.skipif(not runenv.cpu_pinnable(), reason="CPU pins apply on x86-64 with AVX2 only")


def _md5(path: Path) -> str:
    return hashlib.md5(path.read_bytes()).hexdigest()


def _env(**extra: str | None) -> dict[str, str]:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHONPATH", None)
    for k, v in extra.items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    return env


def _run(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"{' '.join(args)}:\n{proc.stdout}\n{proc.stderr}"
    return proc


def test_stage_env_drops_allocator_settings_and_overrides_the_caller() -> None:
    caller = {"PATH": "/bin", "MALLOC_TRIM_THRESHOLD_": "65536", "MALLOC_ARENA_MAX": "2", "GLIBC_TUNABLES": "x=1",
              "OMP_NUM_THREADS": "8", "ATEN_CPU_CAPABILITY": "avx512", "OPENBLAS_CORETYPE": "SkylakeX", "HOME": "/h"}
    env = runenv.stage_env(caller)
    assert not any(k.startswith("MALLOC_") for k in env) and "GLIBC_TUNABLES" not in env
    assert env["PATH"] == "/bin" and env["HOME"] == "/h" and env["OMP_NUM_THREADS"] == "1"
    assert env == {**env, **runenv.pinned()}
    if runenv.cpu_pinnable():
        assert env["ATEN_CPU_CAPABILITY"] == "avx2" and env["OPENBLAS_CORETYPE"] == "Haswell"
    assert runenv.stage_env(env) == env  # a fixed point: a pinned stage does not re-execute again


@pinnable
def test_a_stage_program_reexecutes_into_the_pinned_environment(tmp_path: Path) -> None:
    script = tmp_path / "stage.py"
    script.write_text(textwrap.dedent("""
        import json, os, sys
        from pipeline.runenv import pin_stage
        pin_stage(__name__)
        import numpy, torch
        from numpy._core._multiarray_umath import __cpu_features__ as features
        print(json.dumps({"argv": sys.argv[1:], "env": dict(os.environ), "aten": torch.backends.cpu.get_cpu_capability(),
                          "numpy_avx512": bool(features.get("X86_V4"))}))
    """))
    out = json.loads(_run([sys.executable, str(script), "--flag", "x y"], _env(
        MALLOC_TRIM_THRESHOLD_="65536", ATEN_CPU_CAPABILITY="default", OMP_NUM_THREADS="4",
        PYTHONPATH=str(ROOT))).stdout)
    assert out["argv"] == ["--flag", "x y"]
    assert "MALLOC_TRIM_THRESHOLD_" not in out["env"] and out["env"]["OMP_NUM_THREADS"] == "1"
    assert out["aten"] == "AVX2" and out["numpy_avx512"] is False


def test_the_sweep_gives_a_stage_the_stage_env_not_the_dask_worker_env(tmp_path: Path) -> None:
    """run_stage as the sweep submits it, on a LocalCluster worker under a nanny (Dask's defaults)."""
    distributed = pytest.importorskip("distributed")
    from pipeline.sweep.engine import run_stage

    dump = tmp_path / "env.json"
    spec = {"name": "probe", "cmd": f"{sys.executable} -c \"import json, os; "
                                     f"open('{dump}', 'w').write(json.dumps(dict(os.environ)))\"",
            "wdir": ".", "run_dir": "probe", "outs": []}
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        worker_env = client.run(lambda: dict(os.environ))
        assert any(e.get("MALLOC_TRIM_THRESHOLD_") for e in worker_env.values()), "Dask's nanny default changed"
        result = client.submit(run_stage, spec, str(tmp_path), "test", pure=False).result(timeout=120)
    assert result["rc"] == 0, result["tail"]
    env = json.loads(dump.read_text())
    assert not any(k.startswith("MALLOC_") for k in env)
    assert {k: env.get(k) for k in runenv.pinned()} == runenv.pinned()


@pytest.fixture(scope="module")
def tiny_params_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("runenv")
    full = yaml.safe_load((ROOT / "params.yaml").read_text())
    params = tiny_params(yaml.safe_load((ROOT / "params.yaml").read_text()))
    params["stream"] = {s: {**full["stream"][s], "task": i + 1} for i, s in enumerate(SCENARIOS)}  # ZS0: not in tiny
    params["groups"], params["train"]["snapshots"] = {"I": 1, "II": 2}, [1]
    shorts = [full["stream"][s]["short"] for s in SCENARIOS]
    params["simulate"]["profiles"]["tiny"] = {"train_samples": dict.fromkeys(shorts, 24),
                                              "val_cases": dict.fromkeys(shorts, 5)}
    params["data"] |= {"raw_root": str(base / "raw"), "samples_dir": str(base / "samples"),
                       "maps_dir": str(ROOT / "data" / "maps")}
    params["simulate"]["out_dir"] = str(base / "raw")
    params["train"]["runs_dir"] = str(base / "runs")
    path = base / "params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def _data_digests(params_file: Path, env: dict[str, str], pinned_stage: bool) -> dict[str, str]:
    """Simulate and preprocess SCENARIOS; md5 of every output. ``pinned_stage``: as DVC runs the stages
    (``python -m``, re-executed into the pinned environment); else in-process under ``env`` exactly."""
    p = yaml.safe_load(params_file.read_text())
    raw, samples = Path(p["data"]["raw_root"]), Path(p["data"]["samples_dir"])
    calls = [(stage, ["--params", str(params_file), "--scenario", scenario])
             for scenario in SCENARIOS for stage in ("simulate", "preprocess")]
    if pinned_stage:
        for stage, args in calls:
            _run([sys.executable, "-m", f"pipeline.stages.{stage}", *args], env)
    else:  # every stage in one interpreter: its environment is exactly ``env`` (imported, a stage does not re-execute)
        code = "import sys, typer\n" + "".join(
            f"from pipeline.stages.{stage} import main\nsys.argv = ['x', *{args!r}]\n"
            "try:\n    typer.run(main)\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            for stage, args in calls)
        _run([sys.executable, "-c", code], env)
    files = sorted([*raw.rglob("*.csv"), *samples.rglob("*.parquet")])
    assert len(files) == 4 * len(SCENARIOS)
    return {str(f.relative_to(f.parents[1])): _md5(f) for f in files}


@pytest.mark.slow
@pinnable
def test_data_do_not_depend_on_numpy_dispatch_nor_on_the_callers_blas_kernel(tiny_params_file: Path) -> None:
    base = runenv.stage_env(_env())
    default = _data_digests(tiny_params_file, {**base, "NPY_DISABLE_CPU_FEATURES": ""}, pinned_stage=False)
    all_off = _data_digests(tiny_params_file, {**base, "NPY_DISABLE_CPU_FEATURES": ALL_NUMPY_FEATURES_OFF},
                            pinned_stage=False)
    assert all_off == default
    # the caller asks for AVX-512 OpenBLAS kernels (SkylakeX: what this CPU picked when unpinned) and all
    # numpy features: the stage runs in its own environment and writes the same bytes
    staged = _data_digests(tiny_params_file, _env(OPENBLAS_CORETYPE="SkylakeX", NPY_DISABLE_CPU_FEATURES=None),
                           pinned_stage=True)
    assert staged == default


@pytest.mark.slow
@pinnable
def test_training_numbers_do_not_depend_on_the_callers_aten_capability(tiny_params_file: Path) -> None:
    p = yaml.safe_load(tiny_params_file.read_text())
    if not (Path(p["data"]["samples_dir"]) / "train" / f"{SCENARIOS[0]}.parquet").exists():
        _data_digests(tiny_params_file, runenv.stage_env(_env()), pinned_stage=False)
    metrics, envs = [], []
    for capability in ("default", "avx2", "avx512", None):
        out = Path(p["train"]["runs_dir"]) / f"cap-{capability}"
        _run([sys.executable, "-m", "pipeline.stages.train", "--params", str(tiny_params_file), "--method", "vanilla",
              "--seed", "0", "--buffer-size", "0", "--tasks", "1", "--out", str(out)],
             _env(ATEN_CPU_CAPABILITY=capability, MALLOC_TRIM_THRESHOLD_="65536"))
        metrics.append((out / "metrics.json").read_text())
        envs.append(json.loads((out / "run.json").read_text())["environment"])
    assert all(m == metrics[0] for m in metrics)
    assert all(e["torch_cpu_capability"] == "AVX2" and e["pinned"]["ATEN_CPU_CAPABILITY"] == "avx2"
               and e["pinned"].get("MALLOC_TRIM_THRESHOLD_") is None for e in envs)
