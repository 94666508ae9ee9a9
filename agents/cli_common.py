"""What every ``flexarm`` subcommand shares: one-line errors, the output-folder checks, the argparse number and seed
types with their ranges, the tables and the agents-extra check. Both ``agents.cli`` (the dispatcher) and
``agents.rl_cli`` (train, compare, tune, convert-model) import it, so neither imports the other at module level.

Every number a command accepts has a range, checked by its argparse type: an error is one line naming the option
and the allowed range (``argument --duration: expected a number of seconds in (0, 600], got '1e9'``). The bounds
keep a command within a machine: a simulated episode is at most :data:`DURATION_MAX` seconds, a command runs at
most :data:`SEEDS_MAX` seeds, and the samples an evaluation records are bounded by :data:`SAMPLES_MAX`.

``--seeds`` has one meaning in every command: the seeds by their index in the command's seed set
(``flexarm_env.TEST_SEEDS`` for ``evaluate`` and ``sweep``, ``TRAIN_SEEDS`` for ``train``, where a seed is its own
index), each item an index ``I`` or a half-open range ``A:B`` (``:B`` from 0): ``--seeds 0 10 20``, ``--seeds
0:10``. ``evaluate`` and ``sweep`` add ``--seed-offset K`` to every index, and read one number N alone as the first
N, ``:N`` (their summary names the seeds that ran).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from flexarm_env.params import N_MODES_MAX

__all__ = [
    "AGENTS_EXTRA",
    "DURATION_MAX",
    "SAMPLES_MAX",
    "SEEDS_MAX",
    "CommandError",
    "SeedItem",
    "check_out",
    "make_out",
    "require_agents_extra",
    "select_seeds",
    "table",
]

AGENTS_EXTRA = ("yaml", "torch", "stable_baselines3")  # what the RL commands import (pip install "flexarm[agents]")
DURATION_MAX = 600.0  # [s] the longest simulated episode a command runs (10 min: 600 000 steps of 1 ms)
MODES_MAX = N_MODES_MAX  # assumed modes of the plant and of the design model (the library's own bound)
SEEDS_MAX = 1000  # seeds (evaluate, sweep) or runs (train --seeds) of one command
SAMPLES_MAX = 10_000_000  # control steps x (seeds + 10) one batched evaluation records (about 1.5 GB)
BOOTSTRAP_MAX = 100_000
COUNT_MAX = 1_000_000_000  # agent steps


class CommandError(Exception):
    """A user-facing error of a subcommand: :func:`main` prints it as one line and exits with ``status``."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(" ".join(str(message).split("\n")))
        self.status = status


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``flexarm CMD: error: MESSAGE (see flexarm CMD --help)``, exit 2."""

    def error(self, message: str):  # type: ignore[override]
        text = " ".join(message.split("\n"))
        self.exit(2, f"{self.prog}: error: {text} (see {self.prog} --help)\n")


def require_agents_extra() -> None:
    """CommandError unless yaml, torch and stable-baselines3 import (the RL commands need them)."""
    import importlib

    missing = []
    for name in AGENTS_EXTRA:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    if missing:
        raise CommandError(f'needs the agents extra (missing: {", ".join(missing)}); pip install "flexarm[agents]"')


# --------------------------------------------------------------------------- output folders
def check_out(path: str | Path, what: str = "--out") -> Path:
    """CommandError unless ``path`` is (or can be made) a writable folder; creates nothing."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise CommandError(f"argument {what}: {path} exists and is not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise CommandError(f"argument {what}: cannot create {path}: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise CommandError(f"argument {what}: cannot write to {path} (no write permission in {probe})")
    return path


def make_out(path: str | Path, what: str = "--out") -> Path:
    """:func:`check_out`, then create the folder (an OSError, e.g. on a read-only file system, as CommandError).
    A command that fails afterwards leaves no empty folder: :func:`agents.cli.run` removes it."""
    path = check_out(path, what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"argument {what}: cannot create {path}: {exc.strerror or exc}") from None
    return path


# --------------------------------------------------------------------------- argparse types with ranges
def _interval(low: float, high: float, open_low: bool, fmt: str = "g") -> str:
    return f"{'(' if open_low else '['}{low:{fmt}}, {high:{fmt}}]"


def integer(low: int, high: int, what: str = "an integer") -> Any:
    """An argparse type: an int in ``[low, high]``; the error names the range."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected {what} in [{low}, {high}], got {text!r}")
        return value

    return parse


def real(low: float, high: float, what: str = "a number", open_low: bool = False, unit: str = "") -> Any:
    """An argparse type: a finite float in ``[low, high]`` (``(low, high]`` with ``open_low``)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        inside = value > low if open_low else value >= low
        if not (math.isfinite(value) and inside and value <= high):
            raise argparse.ArgumentTypeError(f"expected {what} in {_interval(low, high, open_low)}{unit}, got {text!r}")
        return value

    return parse


def seconds(low: float, high: float = DURATION_MAX, open_low: bool = True) -> Any:
    """An argparse type: a number of seconds in ``(low, high]`` (``[low, high]`` without ``open_low``)."""
    return real(low, high, "a number of seconds", open_low=open_low)


_positive_int = integer(1, COUNT_MAX, "a positive integer")
_nonnegative_int = integer(0, COUNT_MAX, "an integer >= 0")


def _float(text: str) -> float:
    """An argparse type: a finite number (the range is the caller's, e.g. a sweep parameter's)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


# --------------------------------------------------------------------------- seeds
class SeedItem(tuple):
    """One ``--seeds`` item: ``(start, stop, bare)``, indices ``range(start, stop)``; ``bare`` for a lone number."""

    @property
    def indices(self) -> range:
        return range(self[0], self[1])


def seed_item(text: str) -> SeedItem:
    """An argparse type: ``I`` (one index) or ``A:B`` / ``:B`` (the half-open range of indices)."""
    head, colon, tail = text.partition(":")
    try:
        if not colon:
            i = int(text)
            if i < 0:
                raise ValueError
            return SeedItem((i, i + 1, True))
        start, stop = int(head) if head.strip() else 0, int(tail)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a seed index I >= 0 or a range A:B, got {text!r}") from None
    if not 0 <= start < stop:
        raise argparse.ArgumentTypeError(f"expected a range A:B with 0 <= A < B, got {text!r}")
    return SeedItem((start, stop, False))


def select_seeds(items: Sequence[SeedItem], seed_set: Sequence[int], name: str, offset: int = 0,
                 bare_count: bool = False) -> tuple[list[int], str]:  # fmt: skip
    """The seeds ``items`` select from ``seed_set`` (each index shifted by ``offset``) and how to name them
    (``flexarm_env.TEST_SEEDS[5:7]``). With ``bare_count``, one number N alone is the first N (``:N``)."""
    if bare_count and len(items) == 1 and items[0][2]:
        n = items[0][0]
        if n < 1:
            raise CommandError(f"argument --seeds: expected a count >= 1 or seed indices, got {n}")
        items = [SeedItem((0, n, False))]
    n = sum(len(item.indices) for item in items)
    if n > SEEDS_MAX:  # before the ranges are expanded
        raise CommandError(f"argument --seeds: {n} seeds; at most {SEEDS_MAX}")
    indices = [offset + i for item in items for i in item.indices]
    if len(set(indices)) != len(indices):
        raise CommandError("argument --seeds: a seed is given twice")
    if indices and max(indices) >= len(seed_set):
        raise CommandError(f"argument --seeds: index {max(indices)} (with --seed-offset {offset}) is beyond the "
                           f"{len(seed_set)} seeds of flexarm_env.{name}")  # fmt: skip
    contiguous = indices == list(range(indices[0], indices[0] + len(indices))) if indices else True
    described = (f"flexarm_env.{name}[{indices[0]}:{indices[-1] + 1}]" if contiguous and indices
                 else f"flexarm_env.{name} at indices {', '.join(map(str, indices))}")  # fmt: skip
    return [int(seed_set[i]) for i in indices], described


# --------------------------------------------------------------------------- tables
def _fmt(x: Any) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.4g}" if math.isfinite(x) else str(x)
    return str(x)


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """The rows as a text table (rich's; the first column left-aligned, the others right-aligned), never wrapped."""
    try:
        from rich import box
        from rich.console import Console
        from rich.table import Table
    except ImportError:  # the core install has no rich (it comes with the agents extra)
        return _plain_table(header, rows)
    import io

    t = Table(box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False, header_style=None)
    for i, name in enumerate(header):
        t.add_column(name, justify="left" if i == 0 else "right", no_wrap=True)
    for row in rows:
        t.add_row(*(_fmt(c) for c in row))
    buf = io.StringIO()
    Console(file=buf, width=100_000, color_system=None, highlight=False, emoji=False, markup=False).print(t)
    return "\n".join(line.rstrip() for line in buf.getvalue().splitlines() if line.strip())


def _plain_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cells = [list(header)] + [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in cells]  # fmt: skip
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _add_backend_arguments(p: argparse.ArgumentParser, unit: str) -> None:
    """--backend / --address of the commands whose independent units can run on Ray (agents.grid)."""
    p.add_argument("--backend", choices=("serial", "ray"), default="serial",
                   help=f"run {unit} in this process, or as a Ray task (the same results and files; needs "
                   'pip install "flexarm[distributed]")')  # fmt: skip
    p.add_argument(
        "--address",
        default=None,
        metavar="ADDR",
        help="with --backend ray: join this Ray cluster (default: start a local Ray sized to the machine)",
    )
