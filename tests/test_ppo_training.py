"""Training behaviour: the supervised loss pulls the policy to the oracle; checkpoints, export,
the CLI and --resume."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import checkpoint
from train import config as config_lib
from train import envs
from train import export as export_lib
from train import networks as networks_lib
from train import ppo as ppo_lib
from train import trainer
from train.envs import point_mass

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = {"network.lstm_sizes": (16, 16), "network.policy_hidden_sizes": (32,),
        "network.value_hidden_sizes": (32, 32)}


def _oracle_error(result, env, num_envs=32, steps=20):
  """Mean |policy mean - (tau* - tau_b)| along trajectories driven by the oracle itself, so both
  policies are scored on the same states and histories."""
  policy = jax.jit(trainer.make_policy(result.ppo, result.training_state))
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(123), num_envs))
  carry = networks_lib.init_carry(result.ppo.networks.config, (num_envs,))
  errors = []
  for _ in range(steps):
    target = ppo_lib.sup_target(state.info, residual=True)
    carry, mean = policy(carry, state.obs)
    errors.append(jnp.mean(jnp.abs(mean - target)))
    state = step(state, target)
  return float(jnp.mean(jnp.stack(errors)))


@pytest.mark.slow
def test_supervision_reaches_oracle_far_faster_than_rl_alone():
  env = envs.make("point_mass_oracle", residual=True)
  common = dict(num_envs=16, unroll_length=8, num_minibatches=2, num_updates_per_batch=4,
                episode_length=50, num_timesteps=16 * 8 * 25, learning_rate=1e-3, seed=0, **TINY)
  errors = {}
  for method in ("bor", "resrl"):
    cfg = ppo_lib.make_config(method, **common)
    result = trainer.train(env, cfg)
    errors[method] = _oracle_error(result, env)
    if method == "bor":
      untrained = trainer.TrainResult(result.ppo.init(jax.random.PRNGKey(0)), result.ppo, [])
      errors["untrained"] = _oracle_error(untrained, env)
  print(errors)
  # Untrained, the residual is ~0, so the error is |tau* - tau_b| itself.
  assert errors["untrained"] > 0.6
  # Measured (seed 0): untrained 0.61, bor 0.21, resrl 2.0 N (RL alone drifts away).
  assert errors["bor"] < 0.5 * errors["untrained"]
  assert errors["bor"] < 0.25 * errors["resrl"]


def _tiny_cfg(**kw):
  return ppo_lib.make_config("bor", num_envs=4, unroll_length=8, num_minibatches=2,
                             episode_length=20, num_timesteps=4 * 8 * 3, **{**TINY, **kw})


@pytest.mark.slow
@pytest.mark.parametrize("supervision", ["joint", "phased"])
def test_checkpoint_roundtrip_and_export_give_identical_actions(tmp_path, supervision):
  # phased: one Adam state per phase, the PPO phase's with the adaptive step size in it
  cfg = _tiny_cfg(**({} if supervision == "joint" else
                     {"supervision": "phased", "learning_rate_schedule": "adaptive"}))
  env = envs.make("point_mass_oracle", residual=cfg.residual)
  result = trainer.train(env, cfg)
  ts, ppo = result.training_state, result.ppo
  step = checkpoint.save(str(tmp_path), ts, ppo_lib.config_to_dict(cfg))
  assert step == int(ts.env_steps) == 96
  assert checkpoint.latest_step(str(tmp_path)) == 96
  restored, saved_cfg = checkpoint.restore(str(tmp_path), ppo.init(jax.random.PRNGKey(9)))
  assert ppo_lib.config_from_dict(saved_cfg) == cfg
  for a, b in zip(jax.tree.leaves(ts), jax.tree.leaves(restored)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

  export_dir = str(tmp_path / "export")
  export_lib.export_policy(export_dir, ppo.networks, ts.params["policy"],
                           ts.normalizer["state"], cfg.normalize_observations)
  exported = export_lib.load_exported(export_dir)
  pol_a = jax.jit(trainer.make_policy(ppo, ts))
  pol_b = jax.jit(trainer.make_policy(ppo, restored))
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 3))
  step_env = jax.jit(jax.vmap(env.step))
  ca = cb = networks_lib.init_carry(cfg.network, (3,))
  cc = exported.init_carry((3,))
  for _ in range(10):
    ca, act_a = pol_a(ca, state.obs)
    cb, act_b = pol_b(cb, state.obs)
    cc, act_c = exported.policy_fn(cc, state.obs["state"])
    np.testing.assert_array_equal(np.asarray(act_a), np.asarray(act_b))
    np.testing.assert_array_equal(np.asarray(act_a), np.asarray(act_c))
    state = step_env(state, act_a)
  assert float(jnp.max(jnp.abs(act_a))) > 1e-3

  # Training on from the restored state is the same computation as from the original.
  rs = ppo.reset(jax.random.PRNGKey(3))
  ts_a, _, _ = ppo.training_step(ts, rs)
  ts_b, _, _ = ppo.training_step(restored, rs)
  for a, b in zip(jax.tree.leaves(ts_a.params), jax.tree.leaves(ts_b.params)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  if supervision == "phased":
    assert set(restored.opt_state) == {"rl", "sup"}
    assert float(restored.opt_state["rl"][1].hyperparams["learning_rate"]) != cfg.learning_rate


def test_policy_average_is_polyak_checkpoints_and_acts(tmp_path):
  """`policy_ema`: after each update the average is d * average + (1 - d) * params; it is
  checkpointed, and it is what `make_policy` (evaluations, exports) acts with."""
  cfg = _tiny_cfg(policy_ema=0.5)
  env = envs.make("point_mass_oracle", residual=cfg.residual)
  ppo = ppo_lib.make_ppo(env, cfg)
  ts = ppo.place(ppo.init(jax.random.PRNGKey(0)))
  rs = ppo.reset(jax.random.PRNGKey(1))
  expected = ts.params["policy"]
  for _ in range(3):
    ts, rs, _ = ppo.training_step(ts, rs)
    expected = jax.tree.map(lambda a, p: 0.5 * a + 0.5 * p, expected, ts.params["policy"])
  leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)])
  np.testing.assert_allclose(leaves(ts.policy_average), leaves(expected), rtol=1e-5, atol=1e-7)
  assert np.abs(leaves(ts.policy_average) - leaves(ts.params["policy"])).max() > 1e-5
  assert ts.acting_policy is ts.policy_average

  checkpoint.save(str(tmp_path), ts, ppo_lib.config_to_dict(cfg))
  restored, _ = checkpoint.restore(str(tmp_path), ppo.init(jax.random.PRNGKey(9)))
  np.testing.assert_array_equal(leaves(restored.policy_average), leaves(ts.policy_average))

  obs = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), 3)).obs
  carry = networks_lib.init_carry(cfg.network, (3,))
  _, act = trainer.make_policy(ppo, ts)(carry, obs)
  _, act_avg = trainer.make_policy(ppo, ts.replace(params={**ts.params, "policy": expected},
                                                   policy_average=None))(carry, obs)
  _, act_latest = trainer.make_policy(ppo, ts.replace(policy_average=None))(carry, obs)
  np.testing.assert_allclose(np.asarray(act), np.asarray(act_avg), rtol=1e-4, atol=1e-6)
  assert np.abs(np.asarray(act) - np.asarray(act_latest)).max() > 1e-5

  off = ppo_lib.make_ppo(env, _tiny_cfg()).init(jax.random.PRNGKey(0))
  assert off.policy_average is None and off.acting_policy is off.params["policy"]
  with pytest.raises(config_lib.ConfigError, match=r"policy_ema must lie in \[0, 1\)"):
    _tiny_cfg(policy_ema=1.0)


def test_unknown_robot_lists_known_envs():
  with pytest.raises(KeyError) as e:
    envs.make("no_such_robot")
  assert "point_mass_oracle" in str(e.value)


def _run_cli(out, timesteps, *extra):
  cmd = [sys.executable, "-m", "train.run", "--robot", "point_mass_oracle", "--num-envs", "4",
         "--num-timesteps", str(timesteps), "--seed", "0", "--out", str(out),
         "--set", "unroll_length=8", "--set", "num_minibatches=2", "--set", "episode_length=20",
         "--set", "checkpoint_every=3", "--set", "network.lstm_sizes=16,16",
         "--set", "network.policy_hidden_sizes=32", "--set", "network.value_hidden_sizes=32,32",
         *extra]
  proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  return proc.stdout


def _metrics(out):
  with open(os.path.join(out, "metrics.jsonl")) as f:
    return [json.loads(line) for line in f]


@pytest.mark.slow
def test_cli_tiny_run_then_resume(tmp_path):
  out = tmp_path / "run"
  stdout = _run_cli(out, 4 * 8 * 7, "--method", "bor", "--beta", "0.5")
  assert "steps/s" in stdout and "return" in stdout and "success" in stdout
  cfg = json.load(open(out / "config.json"))
  assert cfg["method"] == "bor" and cfg["w_sup"] == 10.0 and cfg["num_envs"] == 4
  # --beta sets the env config's beta, and nothing else of it.
  assert cfg["env"] == config_lib.to_dict(point_mass.PointMassConfig(beta=0.5))
  assert cfg["network"]["lstm_sizes"] == [16, 16]
  m = _metrics(out)
  assert [r["env_steps"] for r in m] == [32 * i for i in range(1, 8)]
  assert all(np.isfinite(r["loss/total"]) for r in m)
  assert m[-1]["episode/return"] is not None  # episodes of 20 steps finished
  # Every 3 updates, plus the end.
  assert sorted(int(s) for s in os.listdir(out / "checkpoints")) == [96, 192, 224]
  assert sorted(int(s) for s in os.listdir(out / "exports")) == [96, 192, 224]
  assert export_lib.load_exported(str(out / "exports" / "96")).config["env_steps"] == 96
  assert any(f.startswith("events") for f in os.listdir(out / "tb"))
  exported = export_lib.load_exported(str(out / "export"))
  assert exported.config["robot"] == "point_mass_oracle" and exported.config["env_steps"] == 224
  assert exported.config["env"] == {}  # no model-based controller in this env to record
  _, action = exported.policy_fn(exported.init_carry(), jnp.zeros(6))
  assert action.shape == (2,) and bool(jnp.all(jnp.isfinite(action)))

  stdout = _run_cli(out, 4 * 8 * 10, "--resume")
  assert "resumed from" in stdout
  m = _metrics(out)
  steps = [r["env_steps"] for r in m]
  assert steps == [32 * i for i in range(1, 11)]
  assert [r["update"] for r in m] == list(range(1, 11))
  assert json.load(open(out / "config.json"))["num_timesteps"] == 320
  assert 320 in [int(s) for s in os.listdir(out / "checkpoints")]
  assert export_lib.load_exported(str(out / "export")).config["env_steps"] == 320


@pytest.mark.slow
def test_adaptive_learning_rate_holds_the_kl_near_its_target():
  """rsl_rl's adaptive schedule: at a step size far too large for fixed PPO, it lowers the step
  size and keeps the clip fraction and the KL far below the fixed schedule's."""
  env = envs.make("point_mass_oracle", residual=True)
  common = dict(num_envs=16, unroll_length=8, num_minibatches=2, num_updates_per_batch=4,
                episode_length=50, num_timesteps=16 * 8 * 20, learning_rate=3e-2, **TINY)
  out = {}
  for schedule in ("fixed", "adaptive"):
    cfg = ppo_lib.make_config("bor", learning_rate_schedule=schedule, **common)
    rows = trainer.train(env, cfg).metrics[5:]
    out[schedule] = {k: float(np.mean([r[k] for r in rows]))
                     for k in ("policy/kl", "policy/clip_fraction")}
    if schedule == "adaptive":
      lrs = [r["optimizer/learning_rate"] for r in rows]
  print(out)
  # Measured (seed 0): fixed KL 0.96, clip fraction 0.60; adaptive 0.025 and 0.17.
  assert out["adaptive"]["policy/clip_fraction"] < 0.5 * out["fixed"]["policy/clip_fraction"]
  assert out["adaptive"]["policy/kl"] < 0.25 * out["fixed"]["policy/kl"]
  assert max(lrs) < 3e-2 and min(lrs) >= ppo_lib.LR_MIN


@pytest.mark.slow
def test_phased_update_keeps_ppo_in_its_trust_region_and_the_supervised_fit():
  """With a small std the joint loss of eq. 9 moves the mean by several stds per update, so PPO's
  ratio leaves its clip range; the phased update (PPO epochs, then supervised epochs) keeps the
  PPO steps' clip fraction and KL in PPO's range and still fits the oracle's residual."""
  env = envs.make("point_mass_oracle", residual=True)
  common = dict(num_envs=16, unroll_length=8, num_minibatches=2, num_updates_per_batch=4,
                episode_length=50, num_timesteps=16 * 8 * 25, learning_rate=1e-3, seed=0,
                **{"network.init_log_std": -4.0, "network.max_log_std": -4.0}, **TINY)
  out = {}
  for supervision in ("joint", "phased"):
    cfg = ppo_lib.make_config("bor", supervision=supervision, **common)
    result = trainer.train(env, cfg)
    rows = result.metrics[5:]
    out[supervision] = {k: float(np.mean([r[k] for r in rows]))
                        for k in ("policy/kl", "policy/clip_fraction")}
    out[supervision]["error"] = _oracle_error(result, env)
    if supervision == "phased":
      out[supervision]["sup/kl"] = float(np.mean([r["sup/kl"] for r in rows]))
      assert set(result.training_state.opt_state) == {"rl", "sup"}
  print(out)
  # Measured (seed 0): joint clip fraction 0.57, KL 0.70, error 0.24 N; phased 0.26, 0.026 and
  # 0.28 N, with the supervised phase's own KL at 0.75.
  assert out["phased"]["policy/clip_fraction"] < 0.6 * out["joint"]["policy/clip_fraction"]
  assert out["phased"]["policy/kl"] < 0.1 * out["joint"]["policy/kl"]
  assert out["phased"]["sup/kl"] > 10 * out["phased"]["policy/kl"]  # the fit moves on its own
  assert out["phased"]["error"] < 1.5 * out["joint"]["error"]
  assert out["phased"]["error"] < 0.5  # untrained: 0.61 N


def test_phases_follow_the_weights_and_unknown_supervision_is_a_config_error():
  assert ppo_lib.make_config("bor").phases == (("joint", 4),)
  bor = ppo_lib.make_config("bor", supervision="phased", num_updates_per_batch=3,
                            sup_updates_per_batch=5)
  assert bor.phases == (("rl", 3), ("sup", 5))
  assert ppo_lib.make_config("il", supervision="phased").phases == (("sup", 4),)
  assert ppo_lib.make_config("resrl", supervision="phased").phases == (("rl", 4),)
  with pytest.raises(config_lib.ConfigError, match="supervision must be one of"):
    ppo_lib.make_config("bor", supervision="alternating")
  with pytest.raises(config_lib.ConfigError, match="sup_updates_per_batch must be an integer"):
    ppo_lib.make_config("bor", sup_updates_per_batch=-1)


def test_supervised_step_decays_as_inverse_time():
  """`sup_decay_steps`: after t env steps the supervised phase's Adam step is
  lr / (1 + t / sup_decay_steps), in the parameters' change itself and in the logged step size."""
  env = envs.make("point_mass_oracle", residual=True)
  common = dict(supervision="phased", w_rl=0.0, num_envs=4, unroll_length=8, num_minibatches=1,
                sup_updates_per_batch=1, episode_length=20, sup_learning_rate=1e-3, **TINY)
  moves = {}
  for decay in (0, 1000):
    ppo = ppo_lib.make_ppo(env, ppo_lib.make_config("bor", sup_decay_steps=decay, **common))
    ts = ppo.init(jax.random.PRNGKey(0)).replace(env_steps=jnp.asarray(3000, jnp.int32))
    ts = ppo.place(ts)
    rollout, _, stats = ppo.rollout_step(ts, ppo.reset(jax.random.PRNGKey(1)))
    new, metrics = ppo.update_step(ts, rollout, stats)
    moves[decay] = jax.tree.map(lambda a, b: np.asarray(a - b), new.params["policy"],
                                ts.params["policy"])
    if decay:
      np.testing.assert_allclose(float(metrics["optimizer/sup_learning_rate"]), 1e-3 / 4,
                                 rtol=1e-6)
    else:
      assert "optimizer/sup_learning_rate" not in metrics
  # One Adam step from the same state: the decayed step is a quarter of the fixed one.
  fixed, decayed = (np.concatenate([x.ravel() for x in jax.tree.leaves(moves[d])])
                    for d in (0, 1000))
  assert np.abs(fixed).max() > 1e-4
  np.testing.assert_allclose(decayed, fixed / 4, rtol=1e-3, atol=1e-8)
  with pytest.raises(config_lib.ConfigError, match="sup_decay_steps must be an integer"):
    ppo_lib.make_config("bor", sup_decay_steps=-5)


def test_unknown_learning_rate_schedule_is_a_config_error():
  with pytest.raises(config_lib.ConfigError, match="learning_rate_schedule must be one of"):
    ppo_lib.make_config("bor", learning_rate_schedule="cosine")


@pytest.mark.slow
def test_phased_rl_term_improves_on_a_biased_oracle():
  """The RL term acts: on a point mass whose oracle holds it off the origin (a constant torque
  bias, no torque-tracking reward), the phased update with an adaptive PPO step ends nearer the
  origin than imitation and than the joint loss of eq. 9, which only copy the oracle
  (benchmarks/biased_oracle.py)."""
  sys.path.insert(0, os.path.join(REPO, "benchmarks"))
  import biased_oracle
  phased = {"supervision": "phased", "learning_rate_schedule": "adaptive"}
  out = {name: biased_oracle.train_one(method, overrides, seed=0, updates=60, oracle_bias=1.0)
         for name, method, overrides in (("il", "il", {}), ("joint", "bor", {}),
                                         ("phased", "bor", phased))}
  print(out)
  # Measured (seed 0): |x| 0.35 m for IL and the joint loss (the oracle's own 0.25 m per axis),
  # 0.25 m phased, at a PPO clip fraction of 0.19.
  assert out["il"]["error"] > 0.3
  assert out["phased"]["error"] < 0.85 * out["il"]["error"]
  assert out["phased"]["error"] < 0.85 * out["joint"]["error"]
  assert out["phased"]["return"] > out["il"]["return"] + 1.0
  assert 0.05 < out["phased"]["clip"] < 0.4


@pytest.mark.slow
def test_large_batch_defaults_per_sample_on_the_point_mass():
  """`train.params`' large-batch settings (the phased update) against the joint loss at 8 epochs
  that they replaced, and against the small-batch settings, after 262,144 samples of the
  point-mass task (tiny networks, seed 0). Measured on seeds 0-2: 0.133-0.151 N against
  0.209-0.243 N for the joint loss, and 0.042-0.047 N at 512 envs (docs/results.md, "Large
  batches per sample, on the point mass"): per sample the large batch is about 3.2x behind. The
  policy is scored with its last parameters (`policy_ema=0`): the large batch's average over
  about 5 updates does not change training, and after this run's 2 updates it would still weigh
  the initial actor by 0.64."""
  from train import params
  env = envs.make("point_mass_oracle", residual=True)

  def error(num_envs, **extra):
    cfg = ppo_lib.make_config("bor", episode_length=50, num_timesteps=262_144, seed=0, **TINY)
    cfg = config_lib.override(cfg, {"num_envs": num_envs, **params.batch_defaults(num_envs),
                                    "policy_ema": 0.0, **extra})
    return _oracle_error(trainer.train(env, cfg), env)

  large = error(8192)
  joint = error(8192, supervision="joint", num_updates_per_batch=8,
                learning_rate_schedule="fixed", learning_rate=5e-4)
  small = error(512)
  assert large < 0.85 * joint, (large, joint)
  assert large < 5.0 * small, (large, small)
