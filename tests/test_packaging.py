"""The distribution: one version everywhere, an sdist and a wheel that ``twine check`` accepts, and the wheel
installed into a fresh virtual environment running the README's quick start outside the source tree.

The wheel is built without build isolation (no network): from a copy of the source tree, with this environment's
setuptools. The fresh environment gets the wheel with ``--no-deps`` and then sees this environment's installed
dependencies through a path entry in a ``.pth`` file; a path entry's own ``.pth`` files are not processed, so this
environment's editable install of flexarm stays out, and the test checks that every package is imported from the
fresh environment's copy.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("flexarm", "flexarm_env", "baselines", "agents")
IGNORE = shutil.ignore_patterns(".git", ".venv", "site", "build", "dist", "*.egg-info", "__pycache__", ".cache",
                                "runs", "out", ".pytest_cache", ".ruff_cache", "*.nbi", "*.nbc")  # fmt: skip


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return {**env, "MPLBACKEND": "Agg", **extra}


def test_one_version_everywhere() -> None:
    import agents.cli
    import flexarm
    import flexarm_env
    from flexarm_env._version import __version__

    assert flexarm.__version__ == flexarm_env.__version__ == __version__
    assert importlib.metadata.version("flexarm") == __version__
    out = subprocess.run([sys.executable, "-m", "agents.cli", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["flexarm", __version__]
    assert agents.cli  # the command's module


@pytest.fixture(scope="module")
def dist(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``python -m build --no-isolation`` (the sdist, then the wheel from the sdist) of a copy of the tree."""
    tmp = tmp_path_factory.mktemp("build")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=IGNORE)
    out = tmp / "dist"
    proc = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--outdir", str(out), str(src)],
                          capture_output=True, text=True, env=_clean_env())  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def _wheel(dist: Path) -> Path:
    (wheel,) = dist.glob("flexarm-*.whl")
    return wheel


@pytest.mark.slow  # builds the wheel (and installs it into a fresh venv)
def test_twine_check_passes(dist: Path) -> None:
    files = sorted(str(p) for p in dist.iterdir())
    assert any(f.endswith(".tar.gz") for f in files) and any(f.endswith(".whl") for f in files)
    proc = subprocess.run([sys.executable, "-m", "twine", "check", "--strict", *files], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.slow  # builds the wheel (and installs it into a fresh venv)
def test_wheel_holds_the_packages_and_their_data(dist: Path) -> None:
    names = zipfile.ZipFile(_wheel(dist)).namelist()
    for package in PACKAGES:
        assert f"{package}/__init__.py" in names
        assert f"{package}/py.typed" in names
    assert "flexarm_env/_version.py" in names
    assert any(n.startswith("agents/models/") and n.endswith(".pt") for n in names)
    assert any(n.startswith("agents/hyperparams/") and n.endswith(".yml") for n in names)
    assert not any("__pycache__" in n or n.endswith((".nbi", ".nbc")) for n in names)
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    text = zipfile.ZipFile(_wheel(dist)).read(meta).decode()
    from flexarm_env._version import __version__

    assert f"Version: {__version__}" in text
    assert "License-Expression: MIT" in text and "Project-URL: Documentation" in text
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)


def _quick_start() -> str:
    """The README's quick start: its Python blocks up to the FlexArm-v0 section."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert blocks
    return "\n".join(blocks)


@pytest.mark.slow  # builds the wheel (and installs it into a fresh venv)
def test_wheel_runs_the_quick_start_in_a_fresh_venv(dist: Path, tmp_path: Path) -> None:
    target = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(target)
    python = target / ("Scripts/python.exe" if os.name == "nt" else "bin/python")
    # the wheel first, into the empty environment (pip from this environment, aimed at the new interpreter)
    proc = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
                           "--quiet", str(_wheel(dist))], capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    # then this environment's dependencies, as plain path entries after the new site-packages
    deps = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    Path(site, "zz_test_deps.pth").write_text("\n".join(deps) + "\n")

    work = tmp_path / "elsewhere"  # outside the source tree
    work.mkdir()
    check = "\n".join([
        "import importlib.metadata, pathlib",
        "import flexarm, flexarm_env, baselines, agents",
        f"site = pathlib.Path({site!r}).resolve()",
        "for m in (flexarm, flexarm_env, baselines, agents):",
        "    assert site in pathlib.Path(m.__file__).resolve().parents, m.__file__",
        "assert importlib.metadata.version('flexarm') == flexarm.__version__ == flexarm_env.__version__",
        "print('from', site)",
    ])  # fmt: skip
    env = _clean_env(NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    proc = subprocess.run([str(python), "-c", check], cwd=work, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = subprocess.run([str(python), "-c", _quick_start()], cwd=work, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "t = 5.000 s" in proc.stdout
    script = target / ("Scripts/flexarm.exe" if os.name == "nt" else "bin/flexarm")
    out = subprocess.run([str(script), "--version"], cwd=work, env=env, capture_output=True, text=True, check=True)
    from flexarm_env._version import __version__

    assert out.stdout.split() == ["flexarm", __version__]
