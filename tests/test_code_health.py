"""Code-health rules: no function over 60 lines in any source file (numba-compiled kernels exempt), and for the
agents package's training, files and command line, only the command line prints and the library never switches
the matplotlib backend."""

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
PACKAGES = ["flexarm_env", "baselines", "agents", "benchmarks", "examples", "tests"]
SOURCES = sorted(str(p.relative_to(ROOT)) for d in PACKAGES for p in (ROOT / d).rglob("*.py"))
# Decorators under which numba compiles a function (numba's own and flexarm_env.kernels' wrappers of them): a
# compiled kernel is one flat loop by design, so the length rule does not apply to it.
COMPILE_DECORATORS = {"njit", "jit", "_jit", "_internal", "intrinsic", "generated_jit", "vectorize", "guvectorize",
                      "cfunc", "stencil"}  # fmt: skip
MAX_LINES = 60


def _tree(name: str) -> ast.Module:
    return ast.parse((ROOT / name).read_text())


def _decorator_name(node: ast.expr) -> str:
    """The bare name of a decorator: `numba.njit(cache=True)` -> "njit"."""
    if isinstance(node, ast.Call):
        node = node.func
    return node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", "")


def _is_compiled(node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    return any(_decorator_name(d) in COMPILE_DECORATORS for d in node.decorator_list)


def _long_functions(tree: ast.Module) -> list[str]:
    return [f"{n.name} (line {n.lineno}, {n.end_lineno - n.lineno + 1} lines)" for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_compiled(n)
            and n.end_lineno - n.lineno + 1 > MAX_LINES]  # fmt: skip


def test_the_length_rule_sees_every_package():
    assert {"flexarm_env/kernels.py", "baselines/controllers.py", "benchmarks/competitors.py"} <= set(SOURCES)


def test_the_length_rule_exempts_only_compiled_kernels():
    tree = ast.parse("@_internal\ndef k():\n" + "    x = 1\n" * 70 + "\ndef f():\n" + "    x = 1\n" * 70)
    assert _long_functions(tree) == ["f (line 74, 71 lines)"]


@pytest.mark.parametrize("name", SOURCES)
def test_no_function_is_over_60_lines(name):
    long = _long_functions(_tree(name))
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
