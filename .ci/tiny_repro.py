"""`dvc repro` of the whole pipeline on the end-to-end tests' tiny params (tests/tiny_pipeline.py) in a temporary
repository; prints the md5 of every run's metrics.json and of reports/metrics.json, and one digest over all of
them, so that two interpreters (or machines) can be compared by one line. Run with the venv's python:
``.venv/bin/python .ci/tiny_repro.py [--keep DIR]``."""
from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from tiny_pipeline import make_tiny_repo  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--keep", type=Path, help="make the repository here and keep it (default: a temporary one)")
    args = parser.parse_args()
    os.environ["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"  # the venv's dvc
    with tempfile.TemporaryDirectory(prefix="h2c-tiny-") as tmp:
        repo = make_tiny_repo((args.keep or Path(tmp)) / "repo")
        proc = subprocess.run(["dvc", "repro"], cwd=repo, capture_output=True, text=True)
        if proc.returncode:
            sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
            return proc.returncode
        files = sorted((repo / "runs").rglob("metrics.json")) + [repo / "reports" / "metrics.json"]
        digest = hashlib.md5()
        for path in files:
            md5 = hashlib.md5(path.read_bytes()).hexdigest()
            digest.update(f"{path.relative_to(repo)} {md5}\n".encode())
            print(md5, path.relative_to(repo))
        print(f"tiny-repro digest {digest.hexdigest()} ({len(files)} metrics.json files, Python "
              f"{'.'.join(map(str, sys.version_info[:3]))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
