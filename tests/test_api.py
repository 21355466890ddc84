"""`train.train`: in-process training with a progress callback, as Brax's `ppo.train`."""

import json
import os
import re
import subprocess
import sys

import pytest

import train
from train import api
from train import export as export_lib

TINY = {"unroll_length": 8, "network.lstm_sizes": "8,8", "network.policy_hidden_sizes": "8",
        "network.value_hidden_sizes": "8"}
KW = dict(robot="point_mass_oracle", num_envs=4, overrides=TINY, compile_cache="off")


def _rows(out):
  with open(os.path.join(out, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f if line.strip()]


def test_trains_in_process_with_progress_fn_bar_and_export(tmp_path, capsys):
  out = str(tmp_path / "run")
  calls = []
  result = train.train(**KW, num_timesteps=64, out=out, progress_bar=True,
                       progress_fn=lambda step, m: calls.append((step, dict(m))))
  updates = [(s, m) for s, m in calls if "update" in m]
  assert [s for s, _ in updates] == [32, 64]
  assert [m["update"] for _, m in updates] == [1, 2]
  assert all("episode/return" in m and "loss/total" in m for _, m in updates)
  # The callback sees what metrics.jsonl holds, and the result carries the same rows.
  assert [r["env_steps"] for r in _rows(out) if "update" in r] == [32, 64]
  assert [m.get("update") for m in result.metrics if "update" in m] == [1, 2]
  assert int(result.training_state.env_steps) == 64
  assert result.config.num_envs == 4 and result.config.unroll_length == 8
  assert result.export_dir == os.path.join(out, "export")
  assert export_lib.find_export(result.export_dir) is not None
  printed = capsys.readouterr()
  assert "compiling the rollout and the update" in printed.out
  assert "first update after" in printed.out and "done: 64 steps" in printed.out
  # The first update's row splits the time before it: setup (env, controller, training setup)
  # apart from the trainer's compiling, both inside the printed total.
  first = re.search(r"first update after ([\d.]+) s \(setup ([\d.]+) s, compiling ([\d.]+) s\)",
                    printed.out)
  assert first, printed.out
  total, setup, compiling = map(float, first.groups())
  row = next(r for r in _rows(out) if r.get("update") == 1)
  assert 0.0 < row["time/setup_s"] < total and setup + compiling <= total + 0.1
  assert row["time/setup_s"] == pytest.approx(setup, abs=0.06)
  # Its parts (the backend's start, the env's and the training's construction) lie within it.
  parts = [row[f"time/setup_{k}_s"] for k in ("backend", "env", "ppo")]
  assert all(p >= 0.0 for p in parts) and sum(parts) <= row["time/setup_s"], row
  assert "time/setup_s" not in next(r for r in _rows(out) if r.get("update") == 2)
  # tqdm's bar, on stderr: the steps done of the total and its rate.
  assert "training: 100%" in printed.err, printed.err
  assert re.search(r"\b64(\.0)?/64(\.0)? \[", printed.err), printed.err

  # The folder holds a run now: refused, then resumed to a longer budget, then replaced.
  with pytest.raises(api.TrainError, match="holds a run"):
    train.train(**KW, num_timesteps=64, out=out, verbose=False)
  steps = []
  train.train(**KW, num_timesteps=96, out=out, resume=True, verbose=False,
              progress_fn=lambda step, m: steps.append(step))
  assert steps == [96]
  assert [r["env_steps"] for r in _rows(out) if "update" in r] == [32, 64, 96]
  train.train(**KW, num_timesteps=32, out=out, overwrite=True, verbose=False)
  assert [r["env_steps"] for r in _rows(out) if "update" in r] == [32]
  assert capsys.readouterr().err.count("training:") == 0  # verbose=False: no bar either


@pytest.mark.parametrize("kwargs, words", [
    (dict(num_envs=0), "num_envs must be an integer >= 1, got 0"),
    (dict(overrides={"nosuch": 1}), "unknown config key 'nosuch'"),
    (dict(method="nosuch"), "nosuch"),
    (dict(resume=True), "holds no run"),
    (dict(resume=True, overwrite=True), "exclude each other"),
])
def test_bad_input_is_a_one_line_train_error(tmp_path, kwargs, words):
  with pytest.raises(api.TrainError) as e:
    train.train(**{**KW, **kwargs}, num_timesteps=32, out=str(tmp_path / "r"), verbose=False)
  message = str(e.value)
  assert words in message and "\n" not in message, message
  assert not os.path.exists(tmp_path / "r" / "metrics.jsonl")


def test_summary_writer_leaves_torch_and_boto3_unimported(tmp_path):
  # Stand-ins for the optional packages, which announce their import: tensorboardX imports
  # torch and boto3 when present (torch alone took seconds of a GPU run's setup).
  fake = tmp_path / "site"
  for name in ("torch", "boto3"):
    (fake / name).mkdir(parents=True)
    (fake / name / "__init__.py").write_text("import sys\nsys.stderr.write('imported %s\\n')\n"
                                             % name)
  code = ("import sys\nfrom train import api\n"
          f"w = api.summary_writer({str(tmp_path / 'tb')!r})\nw.add_scalar('loss', 1.5, 3)\n"
          "w.close()\nassert 'torch' not in sys.modules and 'boto3' not in sys.modules\n"
          "import torch, boto3\n")  # importable again afterwards
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(
      [str(fake), os.path.dirname(os.path.dirname(os.path.abspath(__file__)))]))
  run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)
  assert run.returncode == 0, run.stderr
  # Only the explicit imports at the end ran the stand-ins.
  assert run.stderr.count("imported torch") == 1 and run.stderr.count("imported boto3") == 1
  event_accumulator = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
  acc = event_accumulator.EventAccumulator(str(tmp_path / "tb"))
  acc.Reload()
  assert [(e.step, e.value) for e in acc.Scalars("loss")] == [(3, 1.5)]
