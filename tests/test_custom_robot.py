"""A robot given by its MJCF file's path reaches the env registry and `train.run`'s checks.
(Evaluating and training one, and its export's record of where it came from, are
notebooks/custom_robot.ipynb's, in tests/test_notebooks.py.)"""

import os

import pytest

from train import envs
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
