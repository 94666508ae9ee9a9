"""Code-health rules for the agents package's training, files and command line: no function over 60
lines, only the command line prints, the library never switches the matplotlib backend."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OWNED = ["agents/cli.py", "agents/cli_common.py", "agents/rl_cli.py", "agents/model_io.py", "agents/grid.py",
         "agents/train.py", "agents/config.py", "agents/tune.py", "agents/zoo.py", "agents/sb3_vec_env.py",
         "agents/shaping.py", "agents/policy.py", "agents/files.py", "agents/checkpoint.py", "agents/state_tree.py",
         "flexarm_env/validate.py"]  # fmt: skip
CLI = {"agents/cli.py", "agents/cli_common.py", "agents/rl_cli.py"}


def _tree(name: str) -> ast.Module:
    return ast.parse((ROOT / name).read_text())


@pytest.mark.parametrize("name", OWNED)
def test_no_function_is_over_60_lines(name):
    long = [f"{n.name} ({n.end_lineno - n.lineno + 1} lines)" for n in ast.walk(_tree(name))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 60]  # fmt: skip
    assert not long, long


@pytest.mark.parametrize("name", sorted(set(OWNED) - CLI))
def test_only_the_command_line_prints(name):
    calls = [n.lineno for n in ast.walk(_tree(name))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "print"]  # fmt: skip
    assert not calls, f"print() at lines {calls}: log through logging instead"


@pytest.mark.parametrize("name", OWNED)
def test_the_library_never_switches_the_matplotlib_backend(name):
    uses = [n.lineno for n in ast.walk(_tree(name)) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
            and n.func.attr in ("use", "switch_backend")]  # fmt: skip
    assert not uses, uses
