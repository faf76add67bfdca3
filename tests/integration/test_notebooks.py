"""Every notebook (jupytext percent scripts in notebooks/) runs end to end in quick mode."""

import os
import subprocess
import sys
import time

import pytest

from tests.conftest import PROJECT_ROOT, SHARED_DATA

NOTEBOOKS = sorted((PROJECT_ROOT / "notebooks").glob("[0-9][0-9]_*.py"))


def test_the_four_notebooks_exist_and_are_jupytext_notebooks():
    jupytext = pytest.importorskip("jupytext")
    assert [p.stem for p in NOTEBOOKS] == ["01_quickstart", "02_the_program", "03_compare_methods",
                                           "04_real_data"]
    for path in NOTEBOOKS:
        notebook = jupytext.read(path)
        kinds = {cell.cell_type for cell in notebook.cells}
        assert kinds == {"markdown", "code"} and len(notebook.cells) >= 6, path.name
        imports = [line for cell in notebook.cells if cell.cell_type == "code"
                   for line in cell.source.splitlines() if line.startswith(("import ", "from "))]
        third_party = {line.split()[1].split(".")[0] for line in imports} - {
            "drakehand", "numpy", "pandas", "matplotlib", "pydrake", "os", "sys", "pathlib"}
        assert not third_party, f"{path.name} imports {third_party}"
        if path.stem == "02_the_program":  # the program, its constraints and solvers: the public API only
            deep = [line for line in imports if line.startswith(("from drakehand.", "import drakehand."))]
            assert not deep, f"{path.name}: {deep}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path):
    if path.stem == "04_real_data" and not SHARED_DATA.is_dir():
        pytest.skip(f"shared recordings not present at {SHARED_DATA}")
    env = {**os.environ, "DRAKEHAND_QUICK": "1", "DRAKEHAND_SHARED_DATA": str(SHARED_DATA),
           "MPLBACKEND": "Agg"}
    start = time.perf_counter()
    done = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)
    seconds = time.perf_counter() - start
    assert done.returncode == 0, done.stderr[-3000:]
    print(f"{path.stem}: {seconds:.1f} s")
