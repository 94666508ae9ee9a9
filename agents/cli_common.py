"""What every ``flexarm`` subcommand shares: one-line errors, the output-folder checks, the argparse number
types and the agents-extra check. Both ``agents.cli`` (the dispatcher) and ``agents.rl_cli`` (train, compare)
import it, so neither imports the other at module level."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["AGENTS_EXTRA", "CommandError", "check_out", "make_out", "require_agents_extra"]

AGENTS_EXTRA = ("yaml", "torch", "stable_baselines3")  # what the RL commands import (pip install "flexarm[agents]")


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
    """:func:`check_out`, then create the folder (an OSError, e.g. on a read-only file system, as CommandError)."""
    path = check_out(path, what)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"argument {what}: cannot create {path}: {exc.strerror or exc}") from None
    return path


def _int_at_least(minimum: int, what: str):
    """An argparse type: an integer >= minimum (``what`` names it in the error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_nonnegative_int = _int_at_least(0, "an integer >= 0")


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _seconds(minimum: float) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
        if not (math.isfinite(value) and value > minimum):
            raise argparse.ArgumentTypeError(f"expected a finite number of seconds > {minimum:g}, got {text!r}")
        return value

    return parse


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
