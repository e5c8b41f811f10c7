"""The notebooks under notebooks/: stored without outputs, each with the Colab cell and a
``parameters`` cell holding ``QUICK = False``, and each executed end to end at ``QUICK = True``
the way a user would (``papermill NB.ipynb out.ipynb -p QUICK True``), checking the files it
promises. A failing cell fails the test with papermill's report of it."""

import json
import os
from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
NAMES = ("01_quickstart", "02_your_nerf", "03_training", "04_editing")

# Files each notebook promises under its WORK folder.
PROMISED = {
    "01_quickstart": ["room/features/synth_00000.npz", "room/obb/synth_00000.npy",
                      "room/preview/synth_00000.png", "nerf_run/config.json", "nerf_run/cameras.json",
                      "nerf_run/metrics.json", "nerf_grid/features/synth_00000.npz",
                      "nerf_grid/obb/synth_00000.npy", "detect/proposals.json", "detect/proposals.npz",
                      "detect/topdown.png", "detect/heatmap.png", "scene.html"],
    "02_your_nerf": ["nerf_run/config.json", "detect_run/proposals.json", "detect_run/topdown.png",
                     "detect_run/sampled_features.npz", "snapshot.ingp", "detect_ngp/proposals.json",
                     "front3d_like/features/room.npz", "detect_grid/proposals.json",
                     "detect_grid/topdown.png"],
    "03_training": ["rooms/synth_split.npz", "run/config.json", "run/train.log", "run/eval.json",
                    "detect/proposals.json", "detect/topdown.png"],
    "04_editing": ["room/features/synth_00000.npz", "nerf_run/config.json", "before/proposals.json",
                   "before/topdown.png", "edited/config.json", "edited/cameras.json", "edited/edit.json",
                   "edited/before_after.png", "after/proposals.json", "after/topdown.png",
                   "boxes_before_after.png"],
}


def _read(name):
    return nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)


def test_every_notebook_is_listed():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_stored_without_outputs(name):
    nb = _read(name)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: cell {i} has outputs"
    assert "widgets" not in nb.metadata


@pytest.mark.parametrize("name", NAMES)
def test_colab_cell_and_parameters_cell(name):
    code = [c for c in _read(name).cells if c.cell_type == "code"]
    assert "google.colab" in code[0].source and "REPO_URL" in code[0].source and "pip" in code[0].source
    tagged = [c for c in code if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1 and "QUICK = False" in tagged[0].source


@pytest.fixture(scope="module")
def quick_env(tmp_path_factory):
    """Environment of the notebook kernels (and the commands they run): CPU, fast compiles, one
    persistent compilation cache."""
    saved = dict(os.environ)
    os.environ.update({
        "JAX_PLATFORMS": "cpu",
        "TF_CPP_MIN_LOG_LEVEL": "2",
        "XLA_FLAGS": "--xla_backend_optimization_level=0",
        "JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR")
                                     or str(tmp_path_factory.mktemp("jax_cache")),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "PYTHONPATH": os.pathsep.join([str(REPO), saved.get("PYTHONPATH", "")]),
    })
    yield
    os.environ.clear()
    os.environ.update(saved)


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_runs_at_quick_size(name, tmp_path, quick_env):
    import papermill

    work = tmp_path / "work"
    out = tmp_path / f"{name}.ipynb"
    papermill.execute_notebook(str(NOTEBOOKS / f"{name}.ipynb"), str(out), cwd=str(NOTEBOOKS),
                               parameters={"QUICK": True, "WORK": str(work)}, kernel_name="python3",
                               progress_bar=False, execution_timeout=600)
    executed = nbformat.read(out, as_version=4)
    errors = [o for c in executed.cells if c.cell_type == "code"
              for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    missing = [f for f in PROMISED[name] if not (work / f).is_file()]
    assert not missing, f"{name}: promised files not written: {missing}"
    for f in PROMISED[name]:
        if f.endswith("proposals.json"):
            assert "proposals" in json.loads((work / f).read_text())
    if name == "04_editing":  # the edited run folder's field removes the one chosen proposal's box
        edit = json.loads((work / "edited/edit.json").read_text())
        field = json.loads((work / "edited/config.json").read_text())["field"]
        assert edit["removed_ids"] == [0] and len(field["removed_boxes"]) == 1
