"""The notebook's code cells run top to bottom (the notebook API works), and it keeps its outputs."""
import json
import pathlib

import matplotlib

NOTEBOOK = pathlib.Path(__file__).parents[1] / "experiments" / "notebook.ipynb"


def test_notebook_cells_execute():
    matplotlib.use("Agg")
    nb = json.loads(NOTEBOOK.read_text())
    env: dict = {}
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            exec(compile("".join(cell["source"]), "notebook", "exec"), env)
    assert env["history"] and all(abs(h["w_mean"] - 1.0) < 0.5 for h in env["history"])
    # make_train under jit(vmap): one curve per Hyper point, and the runs differ
    assert env["curves"]["reward"].shape == (4, env["cfg2"].total_steps)
    assert len({float(x) for x in env["curves"]["reward"][:, -1]}) == 4
    assert env["pi"].env_step == 3000 and env["rc"] == 0


def test_notebook_keeps_its_outputs():
    nb = json.loads(NOTEBOOK.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert all(c["outputs"] for c in code), "run the notebook and save it with its outputs"
    assert any(o["output_type"] == "display_data" and "image/png" in o["data"] for c in code for o in c["outputs"])
