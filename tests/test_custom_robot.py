"""A robot given by its MJCF file's path reaches the env registry, `train.evaluate` and
`train.run`, and its export records where it came from."""

import json
import os
import subprocess
import sys

import pytest

from train import envs
from train import evaluate
from train import params
from train import run

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIPED = os.path.join(REPO, "tests", "data", "small_biped.xml")


def test_a_path_is_a_biped_with_the_bipeds_defaults():
  assert envs.is_biped(BIPED) and not envs.is_biped("point_mass_oracle")
  assert type(envs.default_config(BIPED)).__name__ == "EnvConfig"
  assert params.ppo_defaults(BIPED, "cpu") == params.ppo_defaults("kangaroo", "cpu")
  rel = os.path.relpath(BIPED)
  assert envs.robot_name(rel) == BIPED and envs.robot_name("kangaroo") == "kangaroo"
  with pytest.raises(KeyError, match="no MJCF file 'nowhere.xml'"):
    envs.default_config("nowhere.xml")


def test_train_run_refuses_a_missing_file_in_one_line(tmp_path):
  with pytest.raises(SystemExit) as e:
    run.main(["--robot", "nowhere.xml", "--out", str(tmp_path / "r"), "--compile-cache", "off"])
  assert "no MJCF file" in str(e.value.code) and "\n" not in str(e.value.code)


@pytest.mark.slow
def test_a_custom_robot_evaluates_and_trains(tmp_path, capsys):
  evaluate.main(["--robot", os.path.relpath(BIPED, os.getcwd()), "--policy", "base",
                 "--episodes", "2", "--seconds", "0.5", "--json"])
  out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert out["robot"] == BIPED and out["episodes"] == 2
  assert 0.0 <= out["success_rate"] <= 100.0

  run_dir = tmp_path / "run"
  cmd = [sys.executable, "-m", "train.run", "--robot", BIPED, "--num-envs", "2",
         "--num-timesteps", "16", "--out", str(run_dir), "--set", "unroll_length=8",
         "--set", "num_minibatches=1", "--set", "num_updates_per_batch=1",
         "--set", "network.lstm_sizes=8", "--set", "network.policy_hidden_sizes=8",
         "--set", "network.value_hidden_sizes=8", "--compile-cache", str(tmp_path / "cache")]
  p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900,
                     env=dict(os.environ, JAX_PLATFORMS="cpu"))
  assert p.returncode == 0, p.stderr[-3000:]
  assert json.load(open(run_dir / "config.json"))["robot"] == BIPED
  exported = json.load(open(run_dir / "export" / "config.json"))
  flat = json.dumps(exported)
  assert BIPED in flat and "robot_sha256" in flat
