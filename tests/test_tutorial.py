"""docs/tutorial.ipynb runs top to bottom (here at the test's small budget, TUTORIAL_SMOKE=1, the same cells): no
error, a picture for each of its seven steps, and the committed outputs are a run of these cells (the seeded lines
that do not depend on the budget are the same)."""

import nbformat
from nbclient import NotebookClient

from conftest import ROOT

NOTEBOOK = ROOT / "docs" / "tutorial.ipynb"


def printed(nb) -> list:
    return [line for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.get("output_type") == "stream"
            for line in o["text"].splitlines()]


def images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def test_the_committed_tutorial_has_its_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    steps = [c for c in nb.cells if c.cell_type == "markdown" and c.source.startswith("## ")]
    assert [c.source.split(".")[0] for c in steps] == [f"## {k}" for k in range(1, 8)]
    assert images(nb) == 7 and all(c.outputs for c in nb.cells if c.cell_type == "code" and "plt.show()" in c.source)
    assert any(line.startswith("finished after 12000 iterations") for line in printed(nb))


def test_the_tutorial_runs_top_to_bottom(monkeypatch):
    monkeypatch.setenv("TUTORIAL_SMOKE", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    committed = nbformat.read(NOTEBOOK, as_version=4)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT / "docs")}}).execute()
    assert images(nb) == 7
    lines = printed(nb)
    assert any(line.startswith("finished after 600 iterations") for line in lines)
    schedule = [line for line in printed(committed) if line.startswith("sigma_t:")]
    assert schedule and schedule == [line for line in lines if line.startswith("sigma_t:")]  # seeded, budget-free
    assert len([line for line in lines if line.startswith("pass at iteration")]) == 5
    assert any(line.startswith("SMILE ") and ", BC " in line and ", expert " in line for line in lines)
