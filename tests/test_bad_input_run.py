"""`train.run` on bad input: one-line errors before anything compiles, and safe behaviour on
damaged runs (a damaged newest checkpoint, a torn metrics line, a non-finite loss, a kill).

Every case in the matrix stops in `train.run.main` before an env is built, so each costs well
under a second; the training cases are marked slow.
"""

import json
import logging
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import checkpoint
from train import envs
from train import export as export_lib
from train import ppo as ppo_lib
from train import api
from train import run
from train import trainer
from train.envs import point_mass

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--set", "network.lstm_sizes=16,16", "--set", "network.policy_hidden_sizes=32",
        "--set", "network.value_hidden_sizes=32,32"]


def _saved_run(path, robot="kangaroo", method="bor", **overrides):
  """A folder holding a run's config.json (as `train.run` writes it first)."""
  os.makedirs(path, exist_ok=True)
  cfg = run.default_config(robot, method, overrides)
  with open(os.path.join(path, "config.json"), "w") as f:
    json.dump(ppo_lib.config_to_dict(cfg), f)
  return str(path)


def _error(argv, capsys):
  """The one line `train.run` exits with (SystemExit's message, or argparse's last line)."""
  with pytest.raises(SystemExit) as e:
    run.main(argv + ["--compile-cache", "off"])
  if isinstance(e.value.code, str):
    return e.value.code
  lines = capsys.readouterr().err.strip().splitlines()
  assert e.value.code == 2 and lines, "argparse exits with 2 and its usage"
  return lines[-1]


# (flags, expected words). "{out}" is a fresh folder; "{run}" one holding a Kangaroo BOR run.
MATRIX = [
    (["--num-envs", "0"], "num_envs must be an integer >= 1, got 0"),
    (["--num-envs", "-4"], "num_envs must be an integer >= 1, got -4"),
    (["--num-timesteps", "0"], "num_timesteps must be an integer >= 1"),
    (["--set", "checkpoint_every=0"], "checkpoint_every must be an integer >= 1, got 0"),
    (["--set", "unroll_length=abc"], "unroll_length: expected an integer, got 'abc'"),
    (["--set", "nosuch=1"], "unknown config key 'nosuch'"),
    (["--set", "env_kwargs.betta=1"], "unknown config key 'env_kwargs.betta'"),
    (["--set", "env.betta=1"], "unknown config key 'env.betta'"),
    (["--set", "num_minibatches=3"], "num_minibatches=3 must divide num_envs=8"),
    (["--set", "w_rl=0", "--set", "w_sup=0"], "w_rl and w_sup are both 0"),
    (["--set", "learning_rate=nan"], "learning_rate must be a finite number > 0"),
    (["--set", "discounting=1.5"], "discounting must lie in [0, 1]"),
    (["--set", "network.lstm_sizes=0,4"], "lstm_sizes must hold integers >= 1"),
    (["--set", "network.min_log_std=2"], "network.min_log_std=2.0 exceeds"),
    (["--set", "noequals"], "--set expects KEY=VALUE"),
    (["--out", "/proc/x"], "error: --out /proc/x:"),
    (["--out", "{run}"], "holds a run (config.json); pass --resume to continue it or "
                         "--overwrite to replace it"),
    (["--out", "{out}", "--resume"], "holds no run (no config.json)"),
    (["--out", "{run}", "--resume", "--overwrite"], "not allowed with argument --resume"),
    (["--out", "{run}", "--resume", "--method", "il"], "--method il differs from the saved "
                                                       "run's bor"),
    (["--out", "{run}", "--resume", "--robot", "h1_2"], "--robot h1_2 differs from the saved "
                                                        "run's kangaroo"),
    (["--out", "{run}", "--resume", "--set", "network.lstm_sizes=8,8"],
     "--resume cannot change network"),
    (["--out", "{run}", "--resume", "--set", "residual=false"], "--resume cannot change residual"),
    (["--out", "{torn}", "--resume"], "config.json does not read as JSON"),
    (["--devices", "two"], "--devices expects 'all' or a positive integer"),
    # Refused while the env is built: no config.json is left to block the corrected command.
    (["--set", "env.contact_model=bogus"], "contact_model must be one of ('points', 'wrench')"),
]


@pytest.mark.parametrize("flags,words", MATRIX, ids=[" ".join(m[0]) for m in MATRIX])
def test_train_run_rejects_bad_input_in_one_line(tmp_path, capsys, flags, words):
  paths = {"{out}": str(tmp_path / "fresh"), "{run}": _saved_run(tmp_path / "run")}
  torn = tmp_path / "torn"
  torn.mkdir()
  (torn / "config.json").write_text('{"robot": "kangar')
  paths["{torn}"] = str(torn)
  flags = [paths.get(f, f) for f in flags]
  if "--out" not in flags:
    flags += ["--out", str(tmp_path / "fresh")]
  if "--robot" not in flags:
    flags += ["--robot", "kangaroo"]
  message = _error(flags, capsys)
  assert words in message, message
  assert "\n" not in message.strip()
  assert not os.path.exists(tmp_path / "fresh" / "config.json")  # nothing of a run was written


def test_a_run_folder_stays_untouched_when_refused(tmp_path, capsys):
  out = _saved_run(tmp_path / "run")
  before = open(os.path.join(out, "config.json")).read()
  _error(["--robot", "kangaroo", "--out", out, "--num-envs", "16"], capsys)
  _error(["--robot", "h1_2", "--out", out, "--resume"], capsys)
  assert open(os.path.join(out, "config.json")).read() == before


def test_torn_and_late_metrics_lines_are_dropped(tmp_path, capsys):
  path = tmp_path / "metrics.jsonl"
  rows = [json.dumps({"env_steps": s, "update": i + 1}) for i, s in enumerate((32, 64, 96))]
  path.write_text("\n".join(rows) + "\n" + '{"env_steps": 12')
  api._truncate_metrics(str(path), 64)
  assert [json.loads(l)["env_steps"] for l in path.read_text().splitlines()] == [32, 64]
  assert "dropped 1 unreadable line(s)" in capsys.readouterr().err


def _point_mass_state(tmp_path, steps):
  """Checkpoints of a small point-mass training state at `steps` env steps."""
  env = envs.make("point_mass_oracle", residual=True)
  cfg = ppo_lib.make_config("bor", num_envs=4, **{"network.lstm_sizes": (8,),
                                                  "network.policy_hidden_sizes": (8,),
                                                  "network.value_hidden_sizes": (8,)})
  ppo = ppo_lib.make_ppo(env, cfg)
  ts = ppo.init(jax.random.PRNGKey(0))
  out = str(tmp_path)
  saved = []
  for i, s in enumerate(steps):
    state = ts.replace(env_steps=jnp.asarray(s, ts.env_steps.dtype),
                       params=jax.tree.map(lambda x: x + i, ts.params))
    checkpoint.save(out, state, {"step": s})
    saved.append(state)
  return out, ts, saved


def _damage(out, step):
  """Cuts every data file of checkpoint `step` short, as a failing disk would."""
  root = os.path.join(out, "checkpoints", str(step), "state")
  cut = 0
  for dirpath, _, files in os.walk(root):
    for name in files:
      full = os.path.join(dirpath, name)
      if os.path.getsize(full) > 16 and "ocdbt" in dirpath:
        with open(full, "r+b") as f:
          f.truncate(8)
        cut += 1
  assert cut > 0


def test_damaged_newest_checkpoint_falls_back_to_the_newest_intact_one(tmp_path, caplog):
  out, target, saved = _point_mass_state(tmp_path, (32, 64, 96))
  assert checkpoint.verify(out, 96) is None
  _damage(out, 96)
  assert "bytes" in checkpoint.verify(out, 96)
  with caplog.at_level(logging.WARNING, logger="train.checkpoint"):
    state, config, step = checkpoint.restore_intact(out, target)
  assert step == 64 and config == {"step": 64}
  np.testing.assert_array_equal(jax.tree.leaves(state.params)[0],
                                jax.tree.leaves(saved[1].params)[0])
  assert "checkpoint 96 is damaged" in caplog.text and "resuming from 64" in caplog.text
  # Moved aside, so that training can write step 96 again.
  assert checkpoint.steps(out) == [32, 64]
  assert os.path.isdir(os.path.join(out, "checkpoints.damaged", "96"))
  checkpoint.save(out, saved[2], {"step": 96})
  assert checkpoint.steps(out) == [32, 64, 96]


def test_every_checkpoint_damaged_is_one_error(tmp_path):
  out, target, _ = _point_mass_state(tmp_path, (32, 64))
  for s in (32, 64):
    _damage(out, s)
  with pytest.raises(checkpoint.CheckpointError, match=r"the newest \(64\): .* bytes") as e:
    checkpoint.restore_intact(out, target)
  assert "\n" not in str(e.value)
  assert checkpoint.steps(out) == [32, 64]  # nothing is moved when nothing restores


class _NaNReward(point_mass.PointMassOracle):
  """The point mass, with a NaN reward."""

  def step(self, state, action):
    out = super().step(state, action)
    return out.replace(reward=out.reward * jnp.nan)


@pytest.mark.slow
def test_non_finite_loss_stops_training_naming_the_update():
  env = _NaNReward(point_mass.PointMassConfig())
  cfg = ppo_lib.make_config("bor", num_envs=4, unroll_length=8, num_minibatches=2,
                            num_timesteps=4 * 8 * 5, episode_length=20,
                            **{"network.lstm_sizes": (8,), "network.policy_hidden_sizes": (8,),
                               "network.value_hidden_sizes": (8,)})
  saved = []
  with pytest.raises(trainer.NonFiniteLossError, match=r"non-finite loss at update 1 "):
    trainer.train(env, cfg, checkpoint_fn=saved.append)
  assert not saved  # the broken state is not checkpointed


def _train_cmd(out, steps, *extra):
  return [sys.executable, "-m", "train.run", "--robot", "point_mass_oracle", "--num-envs", "4",
          "--num-timesteps", str(steps), "--out", str(out), "--seed", "3",
          "--set", "unroll_length=8", "--set", "num_minibatches=2", "--set", "episode_length=20",
          "--set", "checkpoint_every=2", *TINY, *extra]


@pytest.mark.slow
def test_kill_and_resume_gives_the_unkilled_runs_steps(tmp_path):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  steps = 32 * 12
  cache = ["--compile-cache", str(tmp_path / "cache")]
  ref = tmp_path / "ref"
  p = subprocess.run(_train_cmd(ref, steps, *cache), cwd=REPO, env=env, capture_output=True,
                     text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-2000:]

  killed = tmp_path / "killed"
  proc = subprocess.Popen(_train_cmd(killed, steps, *cache), cwd=REPO, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  deadline = time.time() + 300
  while time.time() < deadline and not checkpoint_written(killed):
    time.sleep(0.01)
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  assert checkpoint_written(killed), "no checkpoint before the deadline"
  assert not os.path.exists(killed / "export"), "the run ended before the kill"
  print("killed after", len(open(killed / "metrics.jsonl").readlines()), "metrics rows")
  p = subprocess.run(_train_cmd(killed, steps, "--resume", *cache), cwd=REPO, env=env,
                     capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-2000:]
  assert "resumed from" in p.stdout

  def rows(out):
    with open(os.path.join(out, "metrics.jsonl")) as f:
      return [json.loads(l) for l in f]

  got, want = rows(killed), rows(ref)
  assert [r["env_steps"] for r in got] == [32 * i for i in range(1, 13)]  # unique, contiguous
  assert [r["update"] for r in got] == list(range(1, 13))
  assert [r["env_steps"] for r in want] == [r["env_steps"] for r in got]
  final = [export_lib.load_exported(str(o / "export")).config["env_steps"] for o in (ref, killed)]
  assert final == [steps, steps]
  # The exports follow the checkpoints' retention.
  assert sorted(os.listdir(killed / "exports")) == sorted(os.listdir(killed / "checkpoints"))


def checkpoint_written(out):
  root = os.path.join(out, "checkpoints")
  return os.path.isdir(root) and any(
      os.path.exists(os.path.join(root, s, checkpoint.MANIFEST)) for s in os.listdir(root))
