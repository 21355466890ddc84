"""Data-parallel training: N devices compute the same update as one device with the same global
batch. Runs on CPU with virtual devices (`--xla_force_host_platform_device_count`), which must be
set before jax is imported, hence the subprocesses."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from train import losses
from train import parallel
from train import ppo as ppo_lib

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RTOL = 1e-5  # of each leaf's largest magnitude
# Metrics like loss/policy (the mean of normalized advantages times ratios, ~1e-4) are small
# differences of O(1) terms, so they get an absolute tolerance instead.
METRIC_ATOL = 1e-6

# In the child: the first update (4 epochs x 2 minibatches of Adam steps) on 1 and on 2 devices
# from the same seeds, and the per-leaf relative error of the whole TrainingState and metrics.
_FIRST_UPDATE = textwrap.dedent("""
    import json, jax, numpy as np
    from train import config as config_lib, envs, parallel, ppo as ppo_lib
    assert jax.local_device_count() == 2, jax.devices()
    cfg = ppo_lib.make_config(
        "bor", num_envs=8, unroll_length=8, num_minibatches=2, episode_length=6,
        **{"network.lstm_sizes": (16, 16), "network.policy_hidden_sizes": (32,),
           "network.value_hidden_sizes": (32, 32)})
    env = envs.make("point_mass_oracle", residual=True)
    out = {}
    for n in (1, 2):
      ppo = ppo_lib.make_ppo(env, cfg, parallel.resolve_devices(n))
      ts0 = ppo.init(jax.random.PRNGKey(0))
      ts, rs, metrics = ppo.training_step(ts0, ppo.reset(jax.random.PRNGKey(1)))
      out[n] = jax.device_get((ts, metrics))
      if n == 1:
        update_size = max(float(np.max(np.abs(a - b))) for a, b in
                          zip(jax.tree.leaves(ts.params), jax.tree.leaves(ts0.params)))
      if n == 2:
        out["shardings"] = [str(ts.params["value"]["params"]["mlp"]["output"]["kernel"].sharding.spec),
                            str(rs.episode_start.sharding.spec)]
    leaves = jax.tree_util.tree_flatten_with_path(out[1])[0]
    errors = {}
    for (path, a), b in zip(leaves, jax.tree.leaves(out[2])):
      a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
      errors[jax.tree_util.keystr(path)] = (float(np.max(np.abs(a - b))),
                                            float(np.max(np.abs(a))))
    try:
      ppo_lib.make_ppo(env, config_lib.override(cfg, {"num_envs": 9, "num_minibatches": 1}),
                       parallel.resolve_devices(2))
      not_divisible = "no error"
    except ValueError as e:
      not_divisible = str(e)
    print("RESULT " + json.dumps({"errors": errors, "shardings": out["shardings"],
                                  "not_divisible": not_divisible,
                                  "update_size": update_size}))
""")


def _child_env():
  env = dict(os.environ)
  env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
  env["JAX_PLATFORMS"] = "cpu"
  return env


@pytest.fixture(scope="module")
def first_update():
  proc = subprocess.run([sys.executable, "-c", _FIRST_UPDATE], cwd=REPO, env=_child_env(),
                        capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1]
  return json.loads(line[len("RESULT "):])


@pytest.mark.slow
def test_two_devices_give_the_first_update_of_one_device(first_update):
  errors = first_update["errors"]
  # Params, both Adam moments, the normalizer statistics, counters, rng and every metric.
  assert any("normalizer['state'].summed_variance" in k for k in errors)
  assert any(".opt_state" in k for k in errors) and any(".params" in k for k in errors)
  assert len(errors) > 100
  assert first_update["update_size"] > 1e-3  # 8 Adam steps of lr 3e-4 moved the params
  state = {k: err / max(scale, 1e-30) for k, (err, scale) in errors.items() if k.startswith("[0]")}
  worst = max(state, key=state.get)
  # Measured: worst leaf 7e-7 (summation order of the all-reduced gradient and means).
  assert state[worst] < RTOL, (worst, state[worst])
  metrics = {k: v for k, v in errors.items() if k.startswith("[1]")}
  assert len(metrics) > 10
  for name, (err, scale) in metrics.items():
    assert err < max(RTOL * scale, METRIC_ATOL), (name, err, scale)
  for k in ("count", "env_steps", "update_steps", "rng", "episode/done"):
    assert all(v[0] == 0.0 for name, v in errors.items() if k in name), k
  # Params replicated, envs split over the mesh axis.
  assert first_update["shardings"] == ["P()", "P('envs',)"]


@pytest.mark.slow
def test_num_envs_not_divisible_by_devices_is_a_clear_error(first_update):
  msg = first_update["not_divisible"]
  assert "num_envs=9 must be divisible by the device count 2" in msg, msg


def test_cli_rejects_more_devices_than_present(tmp_path):
  cmd = [sys.executable, "-m", "train.run", "--robot", "point_mass_oracle", "--num-envs", "4",
         "--num-timesteps", "32", "--out", str(tmp_path / "run"), "--devices", "3"]
  proc = subprocess.run(cmd, cwd=REPO, env=_child_env(), capture_output=True, text=True,
                        timeout=120)
  assert proc.returncode != 0
  assert "--devices 3: this process has 2 local device(s)" in proc.stderr, proc.stderr[-2000:]


def test_shards_of_minibatches_concatenate_to_the_single_device_minibatches():
  rng = np.random.default_rng(0)
  T, B, M, N = 3, 24, 2, 4
  tr = losses.Transition(
      obs={"state": rng.normal(size=(T, B, 5)), "privileged_state": rng.normal(size=(T, B, 7))},
      action=rng.normal(size=(T, B, 2)), reward=rng.normal(size=(T, B)),
      termination=rng.normal(size=(T, B)), truncation=rng.normal(size=(T, B)),
      episode_start=rng.normal(size=(T, B)), behavior_log_prob=rng.normal(size=(T, B)),
      sup_target=rng.normal(size=(T, B, 2)))
  rollout = jax.tree.map(np.float32, losses.Rollout(
      tr, ((rng.normal(size=(B, 4)), rng.normal(size=(B, 4))),),
      {"state": rng.normal(size=(B, 5)), "privileged_state": rng.normal(size=(B, 7))}))
  key = jax.random.PRNGKey(7)
  single = ppo_lib.shuffle_minibatches(rollout, key, M)
  shards = [parallel.shard_of_minibatches(rollout, key, M, N, s) for s in range(N)]
  # Transitions [M, T, B/M, ...] = concat over shards of [M, T, B/(MN), ...] on the env axis.
  for leaf, *parts in zip(jax.tree.leaves(single.transitions),
                          *[jax.tree.leaves(s.transitions) for s in shards]):
    np.testing.assert_array_equal(leaf, np.concatenate(parts, axis=2))
  for name in ("initial_carry", "bootstrap_obs"):
    for leaf, *parts in zip(jax.tree.leaves(getattr(single, name)),
                            *[jax.tree.leaves(getattr(s, name)) for s in shards]):
      np.testing.assert_array_equal(leaf, np.concatenate(parts, axis=1))
