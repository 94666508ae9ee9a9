"""What every benchmark's ``--json PATH`` writes: its results and the conditions they were measured in.

    {"benchmark": NAME, "args": {...}, "results": {...}, "environment": {commit, date, cpu, cores, python,
     platform, packages: {name: version}}}

``benchmarks/report.py`` reads these files and writes ``docs/benchmarks.md``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("flexarm", "numpy", "numba", "scipy", "gymnasium", "control", "stable-baselines3", "torch")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    """The checkout's commit, with ``+dirty`` when tracked files differ from it; ``unknown`` outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def environment() -> dict[str, Any]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return {
        "commit": commit(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": versions,
    }


def save(path: str | os.PathLike | None, benchmark: str, results: dict[str, Any], args: Any = None) -> None:
    """Write ``results`` of ``benchmark`` with the environment to ``path`` (nothing when ``path`` is None)."""
    if path is None:
        return
    record = {
        "benchmark": benchmark,
        "args": {k: v for k, v in vars(args).items() if k != "json"} if args is not None else {},
        "results": results,
        "environment": environment(),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(record, indent=2, default=str) + "\n")


def training_seconds(run: str | os.PathLike) -> float | None:
    """A run folder's training time [s] (run.json's ``total_seconds``: warm-up and learning), None without one."""
    path = Path(run) / "run.json"
    return float(json.loads(path.read_text())["total_seconds"]) if path.is_file() else None
