"""Every notebook runs top to bottom at its smallest budget (MJX_DCM_QUICK=1)
and shows what it promises (a learning curve, a video frame, the paper's tables). The kernels
share one compilation cache, as a user's runs do. `train_bor` and `paper_tables` run twice in a
row; `custom_robot` writes its runs the same way (`overwrite=True`). One class per notebook, so
that pytest-xdist may run them on different workers."""

import json
import os
import pathlib

import numpy as np
import pytest

from train import reproduce

nbformat = pytest.importorskip("nbformat", reason="needs the notebook extra (nbformat, nbclient)")
nbclient = pytest.importorskip("nbclient", reason="needs the notebook extra (nbformat, nbclient)")

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"


@pytest.fixture
def kernel_env(monkeypatch):
  """The kernels' environment. They inherit the run's JAX compilation cache (conftest.py): a
  second run of a notebook loads its programs instead of compiling them, as a user's does."""
  assert os.environ.get("JAX_COMPILATION_CACHE_DIR")
  for k, v in dict(MJX_DCM_QUICK="1", JAX_PLATFORMS="cpu").items():
    monkeypatch.setenv(k, v)
  return monkeypatch


def _execute(name: str, env, runs: pathlib.Path):
  """Runs notebook `name` in a fresh kernel, which inherits this process's environment."""
  nb = nbformat.read(NOTEBOOKS / name, as_version=4)
  env.setenv("MJX_DCM_RUNS", str(runs))
  client = nbclient.NotebookClient(nb, timeout=2400, kernel_name="python3",
                                   resources={"metadata": {"path": str(NOTEBOOKS)}})
  client.execute()  # a cell's error raises CellExecutionError
  return nb


def _outputs(nb, marker: str):
  """The outputs of the first code cell whose source holds `marker`."""
  cell = next(c for c in nb.cells if c.cell_type == "code" and marker in c.source)
  return cell.outputs


def _has_image(outputs) -> bool:
  """A PNG among the outputs: a figure's own, or inlined in HTML (mediapy's show_image)."""
  return any("image/png" in o.get("data", {})
             or "data:image/png;base64," in o.get("data", {}).get("text/html", "")
             for o in outputs)


def _text(outputs) -> str:
  return "".join(o.get("text", "") + o.get("data", {}).get("text/plain", "") +
                 o.get("data", {}).get("text/markdown", "") for o in outputs)


class TestTrainBor:

  @pytest.mark.slow
  def test_shows_a_curve_a_video_frame_and_exports_onnx(self, tmp_path, kernel_env):
    nb = _execute("train_bor.ipynb", kernel_env, tmp_path)
    assert _has_image(_outputs(nb, "progress_fn=progress")), "no learning curve"
    assert "policy exported to" in _text(_outputs(nb, "progress_fn=progress"))
    assert _has_image(_outputs(nb, "replay.replay(")), "no video frame"
    assert "BOR success" in _text(_outputs(nb, 'evaluate.evaluate(ROBOT, "learned"'))
    assert (tmp_path / "kangaroo_bor" / "policy.onnx").stat().st_size > 1000
    _execute("train_bor.ipynb", kernel_env, tmp_path)  # again, into the same folders


class TestCustomRobot:

  @pytest.mark.slow
  def test_imports_walks_and_trains_an_mjcf_biped(self, tmp_path, kernel_env):
    nb = _execute("custom_robot.ipynb", kernel_env, tmp_path)
    assert _has_image(_outputs(nb, "home pose"))
    assert "'fell': False" in _text(_outputs(nb, "walk.walk(MJCF"))
    export = tmp_path / "my_biped_bor" / "export"
    assert (export / "params.msgpack").exists()
    # The export records the MJCF it was trained on: its path and its content's hash.
    flat = json.dumps(json.load(open(export / "config.json")))
    assert "my_biped.xml" in flat and "robot_sha256" in flat
    evaluated = _text(_outputs(nb, "evaluate.evaluate(MJCF"))
    assert "oracle success" in evaluated and "base   success" in evaluated


class TestPaperTables:

  @pytest.mark.slow
  def test_runs_the_whole_pipeline_small_and_a_rerun_trains_nothing(self, tmp_path, kernel_env):
    """The notebook's small `train.reproduce` (Kangaroo, IL and BOR, 32 steps, 2 episodes of
    0.25 s): every cell of both tables and every figure is filled, and running the notebook again
    only redraws."""
    nb = _execute("paper_tables.ipynb", kernel_env, tmp_path)
    first = _text(_outputs(nb, "reproduce.main("))
    assert "[train] kangaroo_bor_s0: train (new run)" in first
    assert "BOR" in _text(_outputs(nb, '"table3.md"'))
    assert sum("image/png" in o.get("data", {}) for o in _outputs(nb, "figures = sorted(")) == 4
    out = tmp_path / "paper_small"
    t3 = json.load(open(out / "table3.json"))["robots"]["kangaroo"]
    for m in ("oracle", "base", "il", "mbc", "bor"):
      ours = t3[m]["ours"]
      assert ours is not None and ours["episodes"] == 2, m
      assert 0 <= ours["success"][0] <= 100 and np.isfinite(ours["dcm_cm"][0]), m
    assert "not yet measured" not in open(out / "table3.md").read()
    t4 = json.load(open(out / "table4.json"))["robots"]["kangaroo"]
    assert all(t4[b][m]["ours"] is not None for b in ("0.5", "1.0") for m in ("mbc", "bor"))
    terrain = json.load(open(out / "figures" / "uneven_terrain.json"))
    assert all(terrain[m][r] is not None for m in ("oracle", "il", "bor") for r in ("0.0", "0.01"))
    for name in ("training_curves", "torque_tracking", "dcm_foot_tracking", "uneven_terrain"):
      assert os.path.getsize(out / "figures" / f"{name}.png") > 10_000, name
    trace = json.load(open(out / "figures" / "data" / "trace_kangaroo_bor_s0.json"))
    j = trace["actuators"].index("right_hip_pitch")
    assert len(trace["time"]) > 10 and np.isfinite(np.asarray(trace["tau_oracle"])[:, j]).all()
    assert np.abs(np.asarray(trace["tau_oracle"])).max() > 0  # the oracle's QP ran
    # The measured DCM minus the planner's is the env's DCM error.
    err = np.linalg.norm(np.asarray(trace["dcm"]) - np.asarray(trace["dcm_ref"]), axis=-1)
    np.testing.assert_allclose(err, trace["dcm_error"], atol=1e-4)

    run = out / "runs" / "kangaroo_bor_s0"
    metrics = (run / "metrics.jsonl").read_text()
    ckpts = sorted(os.listdir(run / "checkpoints"))
    export = reproduce.read_export(str(run))
    evals = {p.name: p.stat().st_mtime_ns for p in (out / "evals").iterdir()}
    second = _text(_outputs(_execute("paper_tables.ipynb", kernel_env, tmp_path), "reproduce.main("))
    assert "[train] kangaroo_bor_s0: skipped" in second
    assert "[train] kangaroo_il_s0: skipped" in second
    assert "training kangaroo" not in second and "[eval] kangaroo" not in second
    assert (run / "metrics.jsonl").read_text() == metrics
    assert sorted(os.listdir(run / "checkpoints")) == ckpts
    assert reproduce.read_export(str(run)) == export
    assert {p.name: p.stat().st_mtime_ns for p in (out / "evals").iterdir()} == evals
