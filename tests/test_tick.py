"""One control tick for every engine: the MJX env and the C MuJoCo replay run the same
`train.envs.tick.Tick`, so from the same state and keys they give the same torques."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import replay
from train.envs import biped
from train.envs import randomize

ROBOT = "kangaroo"
TICKS = 200

pytestmark = pytest.mark.slow


def test_mjx_env_and_c_mujoco_replay_give_the_same_torques_over_200_ticks():
  """Each tick starts both engines from the MJX state: the replay's physics is replaced by the
  MJX substeps (`BipedEnv.physics`), so what remains is the shared tick on MJX (float32) against
  C MuJoCo (float64) dynamics. The oracle acts, so both the base and the oracle QP run.

  Table I at β = 1 (randomized model, efficiency, delay, command draws) with the sensor noise at
  zero: on a noisy state the base QP at its 14-iteration budget is ill-conditioned enough that
  float32 rounding of the dynamics alone moves its torque by up to tens of N·m on single ticks
  (57 N·m on one of the first 14 ticks of this episode with the noise on), which would measure the
  QP's conditioning rather than the tick. The noise stream itself is drawn either way (its keys
  are checked below), and `test_replay` checks the noisy observation at reset."""
  quiet = randomize.Randomization(noise_torso_pos=0.0, noise_torso_rot=0.0, noise_lin_vel=0.0,
                                  noise_ang_vel=0.0, noise_joint_pos=0.0, noise_joint_vel=0.0)
  config = biped.EnvConfig(beta=1.0, episode_seconds=TICKS * biped.CTRL_DT, randomization=quiet)
  env = biped.BipedEnv(ROBOT, config, residual=False)
  reset, step = jax.jit(env.reset), jax.jit(env.step)

  @jax.jit
  def mjx_substeps(state, ctrl):
    model = env.true_model(state.info["model_params"])
    return env.physics(model, state.data.replace(ctrl=ctrl), biped.SUBSTEPS - state.info["delay"])

  key = jax.random.PRNGKey(7)
  state = reset(key)
  current = {"state": state}

  def injected(m, d, n_before):
    """The replay's physics: the MJX env's substeps from the same state and torque."""
    s = current["state"]
    data, q_obs, v_obs = mjx_substeps(s, s.info["alpha"] * s.info["oracle_torque"])
    d.qpos[:], d.qvel[:] = np.asarray(data.qpos), np.asarray(data.qvel)
    return np.asarray(q_obs, np.float64), np.asarray(v_obs, np.float64), np.bool_(True)

  rep = replay.Replay(ROBOT, replay.load_policy("oracle"), config, physics=injected)
  ep = rep.reset(key)
  worst = {"base": 0.0, "oracle": 0.0}
  for t in range(TICKS):
    # Same streams: keys, command, efficiency and delay are bit-identical every tick.
    info = state.info
    np.testing.assert_array_equal(np.asarray(ep.info["rng"]), np.asarray(info["rng"]))
    np.testing.assert_array_equal(np.asarray(ep.info["command"]), np.asarray(info["command"]))
    assert float(ep.info["alpha"]) == float(info["alpha"])
    assert int(ep.info["delay"]) == int(info["delay"])
    # The same observation (noisy state, τ_b, τ_{t-1}, e′_ξ, e′_foot) and the same torques, to the
    # float32 tolerance of the dynamics.
    np.testing.assert_allclose(np.asarray(ep.obs), np.asarray(state.obs["state"]), atol=2e-3,
                               rtol=1e-3, err_msg=f"observation, tick {t}")
    for name, k in (("base", "base_torque"), ("oracle", "oracle_torque")):
      a, b = np.asarray(ep.info[k]), np.asarray(info[k])
      np.testing.assert_allclose(a, b, atol=2e-3, rtol=1e-3, err_msg=f"{name} torque, tick {t}")
      worst[name] = max(worst[name], float(np.max(np.abs(a - b))))
    if bool(state.done):
      break
    # The replay steps with the MJX env's torque of this tick, then the env steps.
    row = rep.step(ep, np.asarray(info["oracle_torque"]))
    state = step(state, info["oracle_torque"])
    current["state"] = state
    np.testing.assert_allclose(ep.data.qpos, np.asarray(state.data.qpos), atol=1e-6)
    assert row["terminated"] == bool(state.done)
  assert t == TICKS - 1, f"the oracle fell at tick {t}"
  # The replay's row and the env agree on the tracking errors too.
  assert abs(row["dcm_error"] - float(state.metrics["dcm_error"])) < 1e-4
  print(f"max |τ_replay − τ_mjx| over {TICKS} ticks: base {worst['base']:.2e}, "
        f"oracle {worst['oracle']:.2e} N·m")
