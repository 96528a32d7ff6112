"""The notebook's code cells run top to bottom (the notebook API works)."""
import json
import pathlib


def test_notebook_cells_execute():
    nb = json.loads((pathlib.Path(__file__).parents[1] / "experiments" / "notebook.ipynb").read_text())
    env: dict = {}
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            exec(compile("".join(cell["source"]), "notebook", "exec"), env)
    assert env["history"] and all(abs(h["w_mean"] - 1.0) < 0.5 for h in env["history"])
