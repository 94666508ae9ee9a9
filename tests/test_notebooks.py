"""Every notebook in ``notebooks/`` executes without error, in a kernel running this interpreter.

The kernel spec is written into a temporary folder and handed to the kernel manager, so the test does not depend
on a globally registered ``python3`` kernel (which may belong to another Python): the kernel is
``sys.executable -m ipykernel_launcher``. The notebook runs on a copy in a temporary folder (its working
directory), so nothing it writes lands in the repository; the repository root is put on the kernel's
``PYTHONPATH`` so that the packages import even without an installation.
"""

from __future__ import annotations

import gc
import json
import os
import shutil
import sys
import warnings
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
from jupyter_client.kernelspec import KernelSpecManager  # noqa: E402
from jupyter_client.manager import KernelManager  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
KERNEL_NAME = "python3"
CELL_TIMEOUT_S = 300


@pytest.fixture(scope="module")
def kernel_dirs(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """A kernel spec folder whose ``python3`` kernel is this interpreter."""
    kernels = tmp_path_factory.mktemp("jupyter") / "kernels"
    spec_dir = kernels / KERNEL_NAME
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": f"Python 3 ({sys.executable})",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    return [str(kernels)]


def test_notebooks_exist() -> None:
    assert NOTEBOOKS, "no notebook found in notebooks/"


def _images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_stored_notebook_holds_its_figures(path: Path) -> None:
    """The notebooks are stored executed, figures included (the inline backend, not Agg)."""
    assert _images(nbformat.read(path, as_version=4)) > 0


def test_kernel_spec_is_this_interpreter(kernel_dirs: list[str]) -> None:
    spec = KernelSpecManager(kernel_dirs=kernel_dirs).get_kernel_spec(KERNEL_NAME)
    assert spec.argv[0] == sys.executable


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
@pytest.mark.slow  # executes the notebooks in a Jupyter kernel
def test_notebook_executes(path: Path, kernel_dirs: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    copy = tmp_path / path.name
    shutil.copy(path, copy)
    nb = nbformat.read(copy, as_version=4)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]))
    monkeypatch.setenv("MPLBACKEND", "Agg")  # the notebook selects the inline backend itself
    km = KernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=KernelSpecManager(kernel_dirs=kernel_dirs))
    client = nbclient.NotebookClient(
        nb, km=km, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL_NAME, resources={"metadata": {"path": str(tmp_path)}}
    )
    try:
        client.execute()  # raises CellExecutionError on the first failing cell
    finally:
        # collect the kernel client's zmq sockets here, so their ResourceWarning does not surface as
        # an "unraisable exception" in whichever test happens to run the garbage collector next
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ResourceWarning)
            gc.collect()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors
    # under MPLBACKEND=Agg too: the notebook's %matplotlib inline puts its figures into the outputs
    assert _images(nb) > 0
    # the kernel was this interpreter, not a globally registered one
    assert km.kernel_spec is not None and km.kernel_spec.argv[0] == sys.executable
