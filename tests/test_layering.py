"""flexarm_env's modules import one way, layer by layer, with no import circle: read from the source, the imports at
module level and inside functions alike (an import inside a function that closes a loop is a loop)."""

import ast
from pathlib import Path

import pytest

import flexarm_env

PACKAGE = Path(flexarm_env.__file__).parent

# parameters -> modes -> kernels -> robots -> tasks -> envs: a module imports only from its own layer or below
LAYERS = {
    "parameters": ("_version", "validate", "params", "layout", "variant"),
    "modes": ("modes", "basis", "arm", "plant"),
    "kernels": ("kernels", "link_kernels", "arm_kernels"),
    "robots": ("robots", "dynamics"),
    "tasks": ("observation", "reference", "reward", "scenarios", "plants", "task", "render"),
    "envs": ("env", "arm_env", "vector", "__init__"),
}
LAYER_OF = {module: i for i, modules in enumerate(LAYERS.values()) for module in modules}


def package_imports(folder: Path, package: str) -> dict[str, set[str]]:
    """Each module of the package in ``folder`` -> the package's modules it imports, anywhere in its source."""
    modules = {p.stem for p in folder.glob("*.py")}
    graph: dict[str, set[str]] = {}
    for name in modules:
        targets: set[str] = set()
        for node in ast.walk(ast.parse((folder / f"{name}.py").read_text())):
            if isinstance(node, ast.Import):
                targets |= {a.name.split(".")[1] for a in node.names if a.name.startswith(f"{package}.")}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                if node.module == package:  # from package import module
                    targets |= {a.name for a in node.names if a.name in modules}
                elif node.module.startswith(f"{package}."):
                    targets.add(node.module.split(".")[1])
        graph[name] = targets - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of the graph (its modules, the first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt, [*path, nxt])):
                return found
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start, [start])):
            return found
    return None


def test_the_package_has_no_import_circle():
    graph = package_imports(PACKAGE, "flexarm_env")
    assert len(graph) >= 20 and "robots" in graph["dynamics"]  # the modules were read
    assert find_cycle(graph) is None


def test_every_module_imports_from_its_own_layer_or_below():
    graph = package_imports(PACKAGE, "flexarm_env")
    assert set(graph) == set(LAYER_OF), "place a new module in LAYERS"
    upward = [(m, t) for m, targets in graph.items() for t in targets if LAYER_OF[t] > LAYER_OF[m]]
    assert upward == []


def test_the_check_finds_a_circle_closed_by_an_import_inside_a_function(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("import math\n\n\ndef f():\n    from pkg.high import g\n\n    return g()\n")
    (pkg / "mid.py").write_text("from pkg import low\n")
    (pkg / "high.py").write_text("import pkg.mid\n\n\ndef g():\n    return 1\n")
    cycle = find_cycle(package_imports(pkg, "pkg"))
    assert cycle is not None and set(cycle) == {"low", "mid", "high"}
    (pkg / "low.py").write_text("import math\n")  # the loop opened
    assert find_cycle(package_imports(pkg, "pkg")) is None


@pytest.mark.parametrize("module", ["modes", "arm", "kernels", "link_kernels", "arm_kernels"])
def test_the_lower_layers_import_without_the_robots_or_the_envs(module):
    """Below the robots a module does not reach up, even at run time: importing it alone leaves the robots and the
    numpy helpers of the dynamics unimported (a fresh interpreter; the package's __init__ is bypassed)."""
    import subprocess
    import sys

    code = (
        "import importlib.util, sys, types\n"
        f"pkg = types.ModuleType('flexarm_env'); pkg.__path__ = [{str(PACKAGE)!r}]; sys.modules['flexarm_env'] = pkg\n"
        f"importlib.import_module('flexarm_env.{module}')\n"
        "print(sorted(m for m in sys.modules if m in ('flexarm_env.robots', 'flexarm_env.dynamics', "
        "'flexarm_env.task', 'flexarm_env.env')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["[]"]
