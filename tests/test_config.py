"""One configuration system: a dotted override path reaches PPO, network, env, reward,
randomization, planner and WBC fields, and rejects unknown keys and bad values in one line."""

import dataclasses
import json
import subprocess
import sys

import pytest

from train import config
from train import ppo
from train import run
from train.envs import biped


def kangaroo(**overrides):
  return ppo.make_config("bor", "kangaroo", **overrides)


def test_one_path_reaches_every_layer():
  cfg = kangaroo(**{
      "learning_rate": "1e-3", "num_envs": "64", "normalize_advantage": "false",
      "network.lstm_sizes": "64,32", "env.beta": 0.5, "env.episode_seconds": "5",
      "env.qp_iterations": "12", "env.contact_model": "points",
      "env.wbc_overrides.k_xi": "2", "env.planner_overrides.swing_height": "0.08",
      "env.rewards.dcm": "30,5", "env.randomization.mass": "-0.1,0.2",
  })
  assert cfg.learning_rate == 1e-3 and cfg.num_envs == 64 and cfg.normalize_advantage is False
  assert cfg.network.lstm_sizes == (64, 32)
  env = cfg.env
  assert isinstance(env, biped.EnvConfig)
  assert env.beta == 0.5 and env.randomization.beta == 0.5 and env.episode_length == 1000
  assert env.rewards.dcm == (30.0, 5.0) and env.randomization.mass == (-0.1, 0.2)
  # The tables reach the controller and the planner that the env builds.
  e = biped.BipedEnv("kangaroo", env)
  assert e.walker.wbc_cfg.k_xi == 2.0 and e.walker.wbc_cfg.iterations == 12
  assert e.walker.wbc_cfg.contact_model == "points"
  assert e.walker.planner_cfg.swing_height == pytest.approx(0.08)
  assert e.tick.rewards.dcm == (30.0, 5.0) and e.randomization.beta == 0.5


@pytest.mark.parametrize("key,value,words", [
    ("nosuch", "1", "unknown config key 'nosuch'"),
    ("network.nosuch", "1", "NetworkConfig has no field 'nosuch'"),
    ("env.betta", "1", "EnvConfig has no field 'betta'"),
    ("unroll_length", "abc", "unroll_length: expected an integer"),
    ("unroll_length", "1.5", "unroll_length: expected an integer"),
    ("learning_rate", "fast", "learning_rate: expected a number"),
    ("normalize_advantage", "maybe", "expected true or false"),
    ("network.lstm_sizes", "a,b", "network.lstm_sizes: expected an integer"),
    ("env.wbc_overrides.k_xi", "abc", "env.wbc_overrides.k_xi must be a finite number"),
    ("env.wbc_overrides.nosuch", "1", "'nosuch' is not one of"),
    ("env.planner_overrides.mass", "1", "'mass' is not one of"),
    ("env.randomization.beta", "2", "follows env.beta"),
    ("env.episode_seconds", "-1", "episode_seconds must be > 0"),
    ("env.rewards.dcm", "1,2,3", "must be a (weight, lambda) pair"),
    ("env_kwargs.beta", "1", "unknown config key 'env_kwargs.beta'"),
    ("rollout_loop", "python", "rollout_loop must be one of ('scan', 'host')"),
])
def test_unknown_keys_and_bad_values_are_one_line_errors(key, value, words):
  with pytest.raises(config.ConfigError) as e:
    kangaroo(**{key: value})
  assert words in str(e.value) and "\n" not in str(e.value)


def test_saved_config_round_trips_through_json():
  cfg = kangaroo(**{"network.lstm_sizes": "16,16", "env.wbc_overrides.k_xi": 1,
                    "env.beta": 0.7, "env.qp_iterations": 14})
  text = json.dumps(ppo.config_to_dict(cfg))
  back = ppo.config_from_dict(json.loads(text))
  assert back == cfg
  d = json.loads(text)
  d["env"]["nosuch"] = 1
  with pytest.raises(config.ConfigError, match="env.nosuch"):
    ppo.config_from_dict(d)


def test_point_mass_has_its_own_env_config():
  cfg = ppo.make_config("bor", "point_mass_oracle", **{"env.max_position": "1.5"})
  assert cfg.env.max_position == 1.5
  with pytest.raises(config.ConfigError, match="PointMassConfig has no field 'beta_x'"):
    ppo.make_config("bor", "point_mass_oracle", **{"env.beta_x": "1"})
  with pytest.raises(config.ConfigError, match="unknown env"):
    ppo.make_config("bor", "no_such_robot")


def test_backend_defaults_differ_and_flags_win():
  cpu = run.default_config("kangaroo", "bor", {})
  assert cpu.num_envs <= 16  # the CPU default stays small (this suite runs on a CPU)
  assert run.default_config("kangaroo", "bor", {"num_envs": 32}).num_envs == 32
  from train import params
  gpu = params.ppo_defaults("kangaroo", "gpu")
  assert gpu["num_envs"] >= 2048 and params.ppo_defaults("kangaroo", "cpu")["num_envs"] <= 16
  # An accelerator steps the rollout from the host, at any batch and for any env; a CPU scans.
  for robot, batch in (("kangaroo", None), ("kangaroo", 512), ("point_mass_oracle", None)):
    assert params.ppo_defaults(robot, "gpu", batch)["rollout_loop"] == "host"
    assert "rollout_loop" not in params.ppo_defaults(robot, "cpu", batch)
  assert cpu.rollout_loop == "scan"


def test_batch_settings_follow_the_users_batch():
  from train import params
  large = params.ppo_defaults("kangaroo", "gpu")
  assert (large["unroll_length"], large["num_minibatches"], large["num_updates_per_batch"],
          large["sup_updates_per_batch"], large["supervision"], large["policy_ema"]) == (
              16, 16, 4, 12, "phased", 0.8)
  # A small batch on a GPU trains with the small batch's settings, as a CPU does.
  for small in (params.ppo_defaults("kangaroo", "gpu", 512),
                params.ppo_defaults("kangaroo", "gpu", "512"),
                params.ppo_defaults("kangaroo", "cpu")):
    assert (small["unroll_length"], small["num_minibatches"],
            small["num_updates_per_batch"]) == (32, 4, 16)
    assert "supervision" not in small  # the config's default, "joint"
    assert "policy_ema" not in small  # the config's default: act with the last parameters
  assert params.ppo_defaults("kangaroo", "gpu", 512)["num_envs"] == 512
  # A large batch on a CPU takes the large batch's settings; the user's own flags still win.
  cfg = run.default_config("kangaroo", "bor", {"num_envs": 4096, "num_minibatches": 8})
  assert (cfg.num_envs, cfg.unroll_length, cfg.num_minibatches, cfg.num_updates_per_batch,
          cfg.supervision, cfg.phases) == (4096, 16, 8, 4, "phased", (("rl", 4), ("sup", 12)))
  # A batch that is not a number is left to the config's own error.
  with pytest.raises(config.ConfigError, match="num_envs"):
    run.default_config("kangaroo", "bor", {"num_envs": "many"})


@pytest.mark.parametrize("args,words", [
    (["--set", "nosuch=1"], "error: unknown config key 'nosuch'"),
    (["--set", "unroll_length=abc"], "error: unroll_length: expected an integer"),
    (["--set", "env.betta=1"], "error: unknown config key 'env.betta'"),
    (["--set", "noequals"], "error: --set expects KEY=VALUE"),
])
def test_train_run_rejects_bad_config_in_one_line_before_compiling(tmp_path, args, words):
  p = subprocess.run([sys.executable, "-m", "train.run", "--robot", "kangaroo", "--out",
                      str(tmp_path / "run"), "--compile-cache", "off", *args],
                     capture_output=True, text=True, timeout=120)
  assert p.returncode != 0
  lines = [l for l in p.stderr.strip().splitlines() if not l.startswith("Failed to import")]
  assert lines == [lines[-1]] and words in lines[-1], p.stderr
  assert "Traceback" not in p.stderr


def test_dataclass_configs_are_frozen():
  cfg = kangaroo()
  with pytest.raises(dataclasses.FrozenInstanceError):
    cfg.num_envs = 3
