"""Every notebook runs top to bottom on a fresh install (nbclient), is stored without
outputs, and uses the public API only. Notebooks carry their own assertions against the
numbers they interpret (and against docs/reproduction.md where they reproduce the paper).
Notebooks marked slow in SLOW are deselected by default (pyproject addopts; ``-m slow`` runs them)."""
import json
import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NB_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NB_DIR.glob("*.ipynb"))
SLOW = {"03_manipulators", "04_adaptation", "05_human_arm", "06_synergies"}


def _params():
    for p in NOTEBOOKS:
        marks = [pytest.mark.slow] if p.stem in SLOW else []
        yield pytest.param(p, marks=marks, id=p.stem)


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_stored_without_outputs_and_public_api_only(path):
    nb = json.loads(path.read_text())
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            assert not cell.get("outputs") and cell.get("execution_count") is None, path.name
            src = "".join(cell["source"])
            assert not re.search(r"\bhocp\.(_\w+)|from hocp\.\w*\._|\._[a-z]\w*\(", src), (path.name, src)


@pytest.mark.parametrize("path", list(_params()))
def test_notebook_runs_top_to_bottom(path, tmp_path):
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=1200, kernel_name="python3",
                            resources={"metadata": {"path": str(NB_DIR)}})
    client.execute()
    # ends with a figure and a table of numbers that the text interprets
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert any(o.get("output_type") in ("display_data", "execute_result") and "image/png" in o.get("data", {})
               for c in code for o in c.outputs), "no figure was shown"
    assert nb.cells[-1].cell_type == "markdown"
    # each figure shown once: no cell displays two images, no image appears twice
    pngs = [o["data"]["image/png"] for c in code for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(pngs) == len(set(pngs)), "a figure is shown twice"
    for c in code:
        n = sum("image/png" in o.get("data", {}) for o in c.outputs)
        assert n <= 1, f"one cell shows {n} figures: {c.source[:80]!r}"
