"""Plain-MuJoCo replay: walks, reproduces the env's streams and observation, runs exported
policies, and refuses bad checkpoints with a clear message."""

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import export as export_lib
from train import networks as networks_lib
from train import replay as RP
from train.envs import biped
from wbc_jax import walking

ROBOT = "kangaroo"  # walks with the base controller (bruce falls after ~2 s)


def _replay(policy, beta, seconds):
  """`Replay` of `policy` ("base", "oracle" or an export) in its env at (beta, seconds)."""
  pol = RP.load_policy(policy)
  return RP.Replay(ROBOT, pol, RP.policy_env_config(pol, beta, seconds))


@pytest.fixture(scope="module")
def base_replay():
  return _replay("base", beta=1.0, seconds=1.0)


def _export(directory, env, output_bias=0.0, obs_size=None):
  """A tiny LSTM actor for `env`, its output layer zero (plus `output_bias` torque limits)."""
  cfg = networks_lib.NetworkConfig(lstm_sizes=(8,), policy_hidden_sizes=(8,))
  obs = {"state": (obs_size or env.observation_size["state"][0],),
         "privileged_state": env.observation_size["privileged_state"]}
  nets = networks_lib.make_networks(cfg, obs, env.action_size, np.asarray(env.action_scale))
  params = networks_lib.init_params(nets, jax.random.PRNGKey(0))["policy"]
  out = params["params"]["trunk"]["output"]
  out["kernel"] = jnp.zeros_like(out["kernel"])
  out["bias"] = jnp.full_like(out["bias"], output_bias)
  stats = networks_lib.init_statistics(obs["state"][0])
  export_lib.export_policy(str(directory), nets, params, stats,
                             extra_config={"robot": ROBOT, "method": "bor", "residual": True})
  return str(directory)


@pytest.mark.slow
def test_oracle_without_randomization_walks_1s():
  rep = _replay("oracle", beta=0.0, seconds=1.0)
  rows, ep = rep.run(jax.random.PRNGKey(0))
  assert not ep.done and ep.steps == 200
  out = walking.summarize(RP.to_log(rows), ep.done, ep.steps * rep.env.dt, 1.0)
  assert out["dcm_error_cm_max"] < 3.0 and out["dcm_error_cm_mean"] < 1.0
  assert out["foot_error_cm_mean"] < 0.5 and out["qp_fallbacks"] == 0
  # β = 0: nominal model (to float32, as on MJX), α = 1, no noise.
  np.testing.assert_allclose(ep.model.body_mass, rep.nominal.body_mass, rtol=1e-7)
  first = rep.reset(jax.random.PRNGKey(0)).obs
  home = np.asarray(rep.env.home_qpos)[list(rep.env.walker.wbc_cfg.actuated_qpos)]
  np.testing.assert_array_equal(first[:rep.env.action_size], home)
  assert float(ep.info["alpha"]) == 1.0


@pytest.mark.slow
def test_first_observation_matches_mjx_env(base_replay):
  """Same key -> same model draw, command, noise and base torque as `BipedEnv.reset`."""
  key = jax.random.split(jax.random.PRNGKey(3), 10)[2]
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(beta=1.0), residual=True)
  state = jax.jit(env.reset)(key)
  ep = base_replay.reset(key)
  mjx_obs = np.asarray(state.obs["state"])
  assert ep.obs.shape == mjx_obs.shape == env.observation_size["state"]
  nu = env.action_size
  # q′, q̇′ (the noise), τ_{t−1} = 0, e′_ξ, e′_foot: float32 round-off only.
  rest = np.r_[0:2 * nu, 3 * nu:mjx_obs.size]
  np.testing.assert_allclose(np.asarray(ep.obs)[rest], mjx_obs[rest], atol=1e-5)
  # τ_b: the same QP on float64 (C MuJoCo) vs float32 (MJX) dynamics.
  np.testing.assert_allclose(np.asarray(ep.obs)[2 * nu:3 * nu], mjx_obs[2 * nu:3 * nu],
                             atol=2e-3, rtol=1e-3)
  info = state.info
  np.testing.assert_allclose(np.asarray(ep.model.body_mass),
                             np.asarray(info["model_params"].body_mass), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(ep.model.pair_friction),
                             np.asarray(info["model_params"].pair_friction), rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(ep.info["command"]), np.asarray(info["command"]))
  assert float(ep.info["alpha"]) == float(info["alpha"])
  assert int(ep.info["delay"]) == int(info["delay"])
  np.testing.assert_array_equal(np.asarray(ep.info["rng"]), np.asarray(info["rng"]))


@pytest.mark.slow
def test_zero_residual_export_equals_base_and_residual_reaches_motors(base_replay, tmp_path):
  env = base_replay.env
  key = jax.random.PRNGKey(5)

  def roll(rep, n=6):
    ep = rep.reset(key)
    qpos, obs = [], [np.asarray(ep.obs)]
    for _ in range(n):
      rep.step(ep)
      qpos.append(ep.data.qpos.copy())
      obs.append(np.asarray(ep.obs))
    return np.array(qpos), np.array(obs), ep

  q_base, o_base, _ = roll(base_replay)
  zero = base_replay.with_policy(RP.load_policy(_export(tmp_path / "zero", env)))
  q_zero, o_zero, ep = roll(zero)
  assert ep.carry is not None  # the LSTM ran
  np.testing.assert_array_equal(q_zero, q_base)
  np.testing.assert_array_equal(o_zero, o_base)

  # A constant residual of 5% of the limits: τ = clip(τ_b + τ_r) goes to the motors.
  bias = 0.05
  pushed = base_replay.with_policy(RP.load_policy(_export(tmp_path / "bias", env, bias)))
  ep = pushed.reset(key)
  tau_b = np.asarray(ep.info["base_torque"])
  pushed.step(ep)
  tau_max = np.asarray(env.action_scale)
  np.testing.assert_allclose(np.asarray(ep.info["last_torque"]),
                             np.clip(tau_b + bias * tau_max, -tau_max, tau_max), rtol=1e-5)
  assert np.abs(ep.data.qpos - q_base[0]).max() > 0
  # The export's observation size must be the env's.
  with pytest.raises(RP.ReplayError, match="observations"):
    base_replay.with_policy(RP.load_policy(_export(tmp_path / "small", env, obs_size=5)))


def test_bad_policy_directory_is_a_clear_error(base_replay, tmp_path):
  def fails(*argv):
    with pytest.raises(SystemExit) as e:
      RP.main(["--robot", ROBOT, "--seconds", "0.1", *argv])
    err = str(e.value)
    assert err.startswith("error: ") and "\n" not in err
    return err

  assert "neither" in fails("--policy", str(tmp_path / "missing"))
  empty = tmp_path / "empty"
  empty.mkdir()
  assert "looked for config.json and params.msgpack" in fails("--policy", str(empty))
  # A truncated params file beside a valid config: from a real export.
  env = base_replay.env
  bad = _export(tmp_path / "run" / "export", env)
  with open(os.path.join(bad, "params.msgpack"), "r+b") as f:
    f.truncate(100)
  assert "cannot load" in fails("--policy", str(tmp_path / "run"))  # the run DIR is accepted
  with open(os.path.join(bad, "config.json"), "w") as f:
    f.write("{not json")
  assert "cannot load" in fails("--policy", bad)
  # An export of another robot.
  good = _export(tmp_path / "good", env)
  with open(os.path.join(good, "config.json")) as f:
    cfg = json.load(f)
  cfg["robot"] = "bruce"
  with open(os.path.join(good, "config.json"), "w") as f:
    json.dump(cfg, f)
  assert "trained on 'bruce'" in fails("--policy", good)


def test_video_without_a_writer_is_a_clear_error(monkeypatch):
  # Hide both writer libraries, installed or not.
  for mod in ("mediapy", "imageio", "imageio.v2", "imageio_ffmpeg"):
    monkeypatch.setitem(sys.modules, mod, None)
  with pytest.raises(SystemExit) as e:
    RP.main(["--policy", "base", "--robot", ROBOT, "--seconds", "0.1", "--video", "x.mp4"])
  assert "--video: writing a video needs mediapy and ffmpeg, or imageio" in str(e.value)


def test_exports_carry_the_base_controller_they_were_trained_on(tmp_path):
  """Evaluation and replay rebuild the env with the export's contact model and QP budget."""
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(contact_model="wrench", qp_iterations=15),
                       residual=True)
  recorded = export_lib.policy_settings(env)
  assert recorded == {"contact_model": "wrench", "qp_iterations": 15}
  # The default budget (14) differs from the recorded one, so the round trip below is not vacuous.
  assert export_lib.policy_settings(biped.BipedEnv(ROBOT)) == {"contact_model": "wrench",
                                                                "qp_iterations": 14}
  assert export_lib.policy_settings(biped.BipedEnv(ROBOT, biped.EnvConfig(
      contact_model="points"))) == {"contact_model": "points", "qp_iterations": 20}
  # `policy_env_config(policy, beta, seconds)`: the plain EnvConfig of (beta, seconds) with the
  # export's recorded settings (what `policy_env_options` returned) on top.
  options = lambda policy: RP.policy_env_config(policy, 1.0, 5.0)
  plain = lambda **fields: biped.EnvConfig(beta=1.0, episode_seconds=5.0, **fields)
  d = _export(tmp_path / "new", env)
  with open(os.path.join(d, "config.json")) as f:
    cfg = json.load(f)
  cfg["env"] = recorded
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump(cfg, f)
  assert options(RP.load_policy(d)) == plain(**recorded)
  assert options(RP.load_policy("base")) == plain()
  # An export from before the settings were recorded ran with 3D point forces and 20 iterations.
  legacy = RP.load_policy(_export(tmp_path / "legacy", env))
  assert options(legacy) == plain(contact_model="points", qp_iterations=20)
  # Malformed settings are a clear error, in replay and in evaluation.
  cfg["env"] = {"contact_model": "wrench", "solver": "x"}
  with open(os.path.join(d, "config.json"), "w") as f:
    json.dump(cfg, f)
  with pytest.raises(RP.ReplayError, match="env settings"):
    options(RP.load_policy(d))
  from train import evaluate as EV
  with pytest.raises(SystemExit, match="env settings"):
    EV.main(["--checkpoint", d, "--episodes", "1"])
  # The checkpoint's robot is the default; another one is refused before anything runs.
  with pytest.raises(SystemExit, match="trained on 'kangaroo', not 'bruce'"):
    EV.main(["--checkpoint", d, "--robot", "bruce", "--episodes", "1"])
