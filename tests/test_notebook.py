"""notebooks/walkthrough.ipynb runs end to end: its code cells are executed in order
(no Jupyter needed) on a few frames, in a temporary folder, with the Viser server off."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "walkthrough.ipynb"


def code_cells(path: Path) -> list[str]:
    nb = json.loads(path.read_text())
    assert nb["nbformat"] == 4
    return ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]


def test_notebook_has_no_stored_outputs():
    nb = json.loads(NOTEBOOK.read_text())
    for c in nb["cells"]:
        if c["cell_type"] == "code":
            assert not c["outputs"] and c["execution_count"] is None, "clear the notebook's outputs before committing"


def test_walkthrough_runs(tmp_path, monkeypatch):
    pytest.importorskip("twin.synth")
    monkeypatch.setenv("TWIN_NOTEBOOK_FRAMES", "4")
    monkeypatch.setenv("TWIN_NOTEBOOK_OUT", str(tmp_path / "out"))
    monkeypatch.setenv("TWIN_NOTEBOOK_SERVE", "0")
    monkeypatch.chdir(tmp_path)
    ns: dict = {"__name__": "__walkthrough__"}
    for i, src in enumerate(code_cells(NOTEBOOK)):
        assert not any(line.lstrip().startswith(("%", "!")) for line in src.splitlines()), f"cell {i} uses magics"
        exec(compile(src, f"{NOTEBOOK.name}[code cell {i}]", "exec"), ns)  # noqa: S102 - our own notebook
    out = tmp_path / "out"
    assert (out / "walkthrough.rrd").stat().st_size > 0
    assert ns["stats"].frames == 4 and len(ns["run"]) == 4
    assert (out / "debug_sheet.jpg").is_file() == bool(ns["run"].debug_paths(ns["frame"]))
    assert "twin_view" not in ns  # no server was started
