"""The randomized, delayed env (Algorithm 1): shapes, randomization, delay, oracle, rewards, NaN."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from train import export as export_lib
from train.envs import biped
from train.envs import mbc as mbc_lib
from train.envs import randomize
from train.envs import rewards
from train.envs import tick as tick_lib
from wbc_jax import controller
from wbc_jax import walking

ROBOT = "bruce"  # the smallest model: fastest to compile on a CPU


@pytest.fixture(scope="module")
def env_beta1():
  """The β = 1 env, its reset taking β as a traced argument: `reset(keys, beta)`."""
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(beta=1.0))
  reset = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
  step = jax.jit(jax.vmap(env.step))
  return env, reset, step


@pytest.fixture(scope="module")
def mbc_beta1(env_beta1):
  # The MBC baseline on the same env; its filter state lives in its own reset's info.
  mbc = mbc_lib.MBC(env_beta1[0])
  return mbc, jax.jit(jax.vmap(mbc.reset))


@pytest.fixture(scope="module")
def env_beta0():
  # No noise, nominal model, and a fixed 3 ms delay so the observation instant is known.
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(
      beta=0.0, randomization=randomize.Randomization(delay_ms=(3, 3))))
  return env, jax.jit(env.reset), jax.jit(env.step)


@pytest.mark.slow
def test_batch_of_4_steps_finite(env_beta1):
  env, reset, step = env_beta1
  s = reset(jax.random.split(jax.random.PRNGKey(0), 4), 1.0)
  assert s.obs["state"].shape == (4,) + env.observation_size["state"]
  assert s.obs["privileged_state"].shape == (4,) + env.observation_size["privileged_state"]
  for _ in range(3):
    s = step(s, jnp.zeros((4, env.action_size)))
  for x in (s.obs["state"], s.obs["privileged_state"], s.reward, s.info["base_torque"],
            s.info["oracle_torque"]):
    assert np.all(np.isfinite(np.asarray(x)))
  assert np.all(np.abs(np.asarray(s.info["oracle_torque"])) <= np.asarray(env.action_scale) + 1e-4)
  # The randomized envs differ: base torques (noisy state) and true masses.
  masses = np.asarray(s.info["model_params"].body_mass)
  assert np.ptp(masses[:, 1:], axis=0).max() > 0
  assert np.ptp(np.asarray(s.info["base_torque"]), axis=0).max() > 0


@pytest.mark.slow
def test_randomized_fields_within_table_ranges():
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(beta=1.0))
  nom = randomize.nominal_params(env.mjx_model)
  keys = jax.random.split(jax.random.PRNGKey(1), 256)
  p = jax.vmap(lambda k: randomize.sample_params(env.mjx_model, k, env.randomization))(keys)

  def ratio(a, b):
    b = np.asarray(b)
    return np.asarray(a)[:, b > 0] / b[b > 0]

  for got, nominal, (lo, hi) in [(p.body_mass, nom.body_mass, (0.8, 1.5)),
                                 (p.dof_frictionloss, nom.dof_frictionloss, (0.5, 1.1)),
                                 (p.dof_damping, nom.dof_damping, (0.5, 1.2)),
                                 (p.pair_friction[:, :, 0], nom.pair_friction[:, 0], (0.5, 1.1))]:
    r = ratio(got, nominal)
    assert r.min() >= lo - 1e-6 and r.max() <= hi + 1e-6
    assert r.std(axis=0).min() > 0.05  # they really differ across envs
  # Inertia scales with the mass of its body.
  np.testing.assert_allclose(np.asarray(p.body_inertia)[:, 1:, 0] / np.asarray(nom.body_inertia)[1:, 0],
                             ratio(p.body_mass, nom.body_mass), rtol=1e-5)
  alpha, delay = jax.vmap(lambda k: randomize.sample_step(k, env.randomization))(keys)
  assert float(alpha.min()) >= 0.8 and float(alpha.max()) <= 1.0 and float(alpha.std()) > 0.03
  assert set(np.unique(np.asarray(delay))) == {2, 3, 4}
  # Playground form: a batched model with in_axes on the randomized fields only.
  batched, in_axes = randomize.domain_randomize(env.mjx_model, keys[:8], env.randomization)
  assert batched.body_mass.shape == (8,) + env.mjx_model.body_mass.shape
  assert in_axes.body_mass == 0 and in_axes.geom_size is None


def test_beta_zero_is_nominal_and_noise_free():
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(beta=0.0))
  p = randomize.sample_params(env.mjx_model, jax.random.PRNGKey(3), env.randomization)
  for a, b in zip(p, randomize.nominal_params(env.mjx_model)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  q, v = jnp.asarray(env.robot.home_qpos, jnp.float32), jnp.linspace(-1, 1, env.mj_model.nv)
  qn, vn = randomize.noisy_state(jax.random.PRNGKey(4), q, v, env.randomization)
  np.testing.assert_allclose(np.asarray(qn), np.asarray(q), atol=1e-7)
  np.testing.assert_allclose(np.asarray(vn), np.asarray(v), atol=1e-7)
  alpha, _ = randomize.sample_step(jax.random.PRNGKey(5), env.randomization)
  assert float(alpha) == 1.0
  with pytest.raises(ValueError, match="beta"):
    randomize.Randomization(beta=-1.0)


def test_an_explicit_beta_is_the_configs():
  """The randomization at an explicit (traced) β draws what the config's β draws."""
  env = biped.BipedEnv(ROBOT, biped.EnvConfig(beta=1.0))
  half = biped.BipedEnv(ROBOT, biped.EnvConfig(beta=0.5)).randomization
  key = jax.random.PRNGKey(3)
  q, v = jnp.asarray(env.robot.home_qpos, jnp.float32), jnp.linspace(-1, 1, env.mj_model.nv)
  b = jnp.float32(0.5)
  for want, got in [
      (randomize.sample_params(env.mjx_model, key, half),
       jax.jit(lambda k, b: randomize.sample_params(env.mjx_model, k, env.randomization, b))(
           key, b)),
      (randomize.sample_step(key, half), randomize.sample_step(key, env.randomization, b)),
      (randomize.noisy_state(key, q, v, half), randomize.noisy_state(key, q, v,
                                                                     env.randomization, b))]:
    for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
      np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-7)
  assert not np.allclose(randomize.sample_step(key, env.randomization)[0],
                         randomize.sample_step(key, half)[0])  # β matters


@pytest.mark.slow
def test_a_traced_beta_reaches_the_model_draw_the_noise_and_the_motors(env_beta1):
  """`reset(key, beta)`: one program at every β (an evaluation's sweep). At β = 1 it draws the
  model that the config's β draws; at β = 0 the model is nominal, the base's view noise-free and
  the motors lossless, through the episode's steps (`info["beta"]`)."""
  env, reset, step = env_beta1  # compiled already by test_batch_of_4_steps_finite
  keys = jax.random.split(jax.random.PRNGKey(11), 4)
  drawn = reset(keys, 1.0).info["model_params"]
  k_model = jax.vmap(lambda k: env.tick.first_clock(k)[0])(keys)
  want = jax.vmap(lambda k: randomize.sample_params(env.mjx_model, k, env.randomization))(k_model)
  for w, g in zip(want, drawn):
    np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6)
  s = reset(keys, 0.0)
  nominal = randomize.nominal_params(env.mjx_model)
  for w, g in zip(nominal, s.info["model_params"]):
    np.testing.assert_allclose(np.asarray(g), np.broadcast_to(np.asarray(w), g.shape), rtol=1e-6)
  nu = env.action_size
  actuated = np.asarray(env.walker.wbc_cfg.actuated_qpos)
  np.testing.assert_allclose(np.asarray(s.obs["state"])[:, :nu],
                             np.asarray(s.data.qpos)[:, actuated], atol=1e-6)
  for _ in range(2):
    s = step(s, jnp.zeros((4, nu)))
    np.testing.assert_array_equal(np.asarray(s.info["alpha"]), 1.0)
    np.testing.assert_array_equal(np.asarray(s.info["beta"]), 0.0)


@pytest.mark.slow
def test_delay_shifts_the_base_observation(env_beta0):
  env, reset, step = env_beta0
  s0 = reset(jax.random.PRNGKey(0))
  s1 = step(s0, jnp.zeros((env.action_size,)))
  # Replay the physics: the base saw the state 3 ms before the tick, i.e. after 2 substeps.
  model = env.true_model(s0.info["model_params"])
  d = s0.data.replace(ctrl=s0.info["alpha"] * s0.info["base_torque"])
  qs = []
  physics = jax.jit(mjx.step)  # compiled once: faster than five eager steps
  for _ in range(5):
    d = physics(model, d)
    qs.append(np.asarray(d.qpos)[np.asarray(env.walker.wbc_cfg.actuated_qpos)])
  seen = np.asarray(s1.obs["state"])[:env.action_size]
  np.testing.assert_allclose(seen, qs[1], atol=1e-5)
  assert np.abs(qs[1] - qs[4]).max() > 1e-4  # the delay matters: the tick state differs
  np.testing.assert_allclose(np.asarray(s1.data.qpos)[np.asarray(env.walker.wbc_cfg.actuated_qpos)],
                             qs[4], atol=1e-5)


@pytest.mark.slow
def test_oracle_torque_times_alpha_is_true_model_controller(env_beta1):
  env, reset, step = env_beta1  # the batch of 4 of test_batch_of_4_steps_finite: compiled once
  s0 = reset(jax.random.split(jax.random.PRNGKey(7), 4), 1.0)
  s1 = step(s0, jnp.zeros((4, env.action_size)))
  s0, s1 = jax.tree.map(lambda x: x[0], (s0, s1))

  @jax.jit  # one compile: faster than the same calls eagerly
  def true_model_controller(s0, s1):
    model = env.true_model(s1.info["model_params"])
    dyn = env.dynamics(model, s1.data, s1.data.qpos, s1.data.qvel)
    _, refs = env.walker.plan(s0.info["planner"], dyn, s1.info["command"], s1.info["time"])
    return controller.control(dyn, walking.task_references(refs), env.walker.wbc_cfg,
                              s1.info["model_params"].pair_friction[:, 0])[0]

  tau = true_model_controller(s0, s1)
  lim = np.asarray(env.action_scale)
  expect = np.clip(np.asarray(tau) / float(s1.info["alpha"]), -lim, lim)
  np.testing.assert_allclose(np.asarray(s1.info["oracle_torque"]), expect, rtol=1e-4, atol=1e-3)
  assert float(s1.info["alpha"]) < 1.0  # β = 1: the efficiency is really compensated


def test_paired_dynamics_are_the_true_and_the_nominal_pass(env_beta1):
  """`dynamics_pair` (one forward pass vmapped over the true and the nominal model) gives the
  numbers of two `dynamics` calls, in the order (true model at the true state, nominal model at
  the base policy's view)."""
  env, reset, _ = env_beta1
  s = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(7), 4), 1.0))
  q_n, v_n = s.data.qpos.at[7:].add(0.05), s.data.qvel + 0.1

  @jax.jit
  def both(s):
    p = s.info["model_params"]
    paired = env.dynamics_pair(p, s.data, s.data.qpos, s.data.qvel, q_n, v_n)
    apart = (env.dynamics(env.true_model(p), s.data, s.data.qpos, s.data.qvel),
             env.dynamics(env.mjx_model, s.data, q_n, v_n))
    return paired, apart

  paired, apart = both(s)
  for a, b in zip(jax.tree.leaves(paired), jax.tree.leaves(apart)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
  # The two halves are two models at two states: masses and joint angles both differ.
  assert not np.allclose(np.asarray(paired[0].M), np.asarray(paired[1].M), rtol=1e-3)
  assert not np.allclose(np.asarray(paired[0].qpos), np.asarray(paired[1].qpos))


def test_reward_terms_match_table_iii():
  cfg = rewards.RewardConfig()
  e_dcm, e_foot, e_rot = jnp.array([0.03, 0.04, 0.0]), jnp.ones((2, 3)) * 0.01, jnp.array([0.1, 0, 0])
  tau, tau_star, tau_prev = jnp.array([10.0, 0.0]), jnp.array([7.0, 4.0]), jnp.array([10.0, 2.0])
  t = rewards.reward_terms(cfg, e_dcm, e_foot, e_rot, tau, tau_star, tau_prev, 1.0)
  assert float(t["dcm"]) == pytest.approx(20 * np.exp(-10 * 0.05), rel=1e-6)
  assert float(t["foot"]) == pytest.approx(5 * np.exp(-10 * np.sqrt(6) * 0.01), rel=1e-6)
  assert float(t["torso_rot"]) == pytest.approx(1 * np.exp(-10 * 0.1), rel=1e-6)
  assert float(t["torque"]) == pytest.approx(5 * np.exp(-0.01 * 5.0), rel=1e-6)
  assert float(t["smooth"]) == pytest.approx(0.01 * np.exp(-0.01 * 2.0), rel=1e-6)
  assert float(t["termination"]) == -20.0
  no_tau = rewards.reward_terms(dataclasses.replace(cfg, use_torque_reward=False), e_dcm, e_foot,
                                e_rot, tau, tau_star, tau_prev, 0.0)
  assert float(no_tau["torque"]) == 0.0 and float(no_tau["termination"]) == 0.0


def test_termination_at_20cm_dcm_error():
  cfg = biped.EnvConfig()
  assert cfg.dcm_termination == 0.2
  f = lambda e, z=1.0, ok=True: float(rewards.termination(
      cfg.dcm_termination, jnp.array([e, 0.0, 0.0]), z, jnp.array(ok), 0.5))
  assert f(0.19) == 0.0 and f(0.21) == 1.0
  assert f(0.0, z=0.4) == 1.0  # fell
  assert f(0.0, ok=False) == 1.0 and f(np.nan) == 1.0


@pytest.mark.slow
def test_nan_state_ends_episode_without_spreading(env_beta0):
  env, reset, step = env_beta0
  s0 = reset(jax.random.PRNGKey(0))
  bad = s0.replace(data=s0.data.replace(qvel=jnp.full_like(s0.data.qvel, jnp.nan)))
  s1 = step(bad, jnp.zeros((env.action_size,)))
  assert float(s1.done) == 1.0 and float(s1.metrics["nonfinite"]) == 1.0
  for x in (s1.obs["state"], s1.obs["privileged_state"], s1.reward, s1.data.qpos, s1.data.qvel,
            s1.info["base_torque"], s1.info["oracle_torque"]):
    assert np.all(np.isfinite(np.asarray(x)))
  s2 = step(s1, jnp.zeros((env.action_size,)))  # continuing from it stays finite
  assert np.all(np.isfinite(np.asarray(s2.obs["state"])))


def test_cpu_batches_stay_off_lapack(random_qps):
  from wbc_jax import qp as qplib
  qp = qplib.QP(*[jnp.asarray(a, jnp.float32) for a in random_qps(42, 6, 72, 12, seed=3)])
  hlo = lambda solve, n: jax.jit(jax.vmap(solve)).lower(
      jax.tree.map(lambda a: a[:n], qp)).as_text()
  auto = lambda q: qplib.solve(q, 5).x  # the env's default
  assert "lapack" not in hlo(auto, 4) and "lapack" not in hlo(auto, 12)
  assert "lapack" in hlo(lambda q: qplib.solve(q, 5, "qpax").x, 4)  # what the check catches
  # The dense solver reaches qpax's solution (its stabilized iterates differ on the way).
  converged = lambda solver: np.asarray(jax.jit(jax.vmap(
      lambda q: qplib.solve(q, 30, solver).x))(qp))
  np.testing.assert_allclose(converged("auto"), converged("qpax"), rtol=2e-3, atol=2e-3)


_QP_FIELDS = ("Q", "q", "A", "b", "G", "h")
_TWO_SOLVES = """
import jax, jax.numpy as jnp, numpy as np
from wbc_jax import qp as qplib
data = np.load({qps!r})  # the batches of 64 random QPs of seeds 1 and 2
qa, qb = [qplib.QP(*[jnp.asarray(data[k + str(s)], jnp.float32) for k in {fields!r}])
          for s in (1, 2)]
solve = lambda q: qplib.solve(q, 20).x  # "auto", as in the env
both = jax.jit(jax.vmap(lambda a, b: (solve(a), solve(b))))  # independent, like base and oracle
for _ in range(100):
  jax.block_until_ready(both(qa, qb))
print("ok")
"""


@pytest.mark.slow
def test_batched_base_and_oracle_solves_do_not_deadlock_on_the_cpu(tmp_path, random_qps):
  """Two independent batched qpax solves (the env's base and oracle QPs) at batch 64 deadlock
  jaxlib's CPU LAPACK thread pool on a 2-core machine; the "auto" solver, which the env uses, is
  LAPACK-free on a CPU. In a subprocess, so that a hang fails the test instead of the suite."""
  import subprocess
  import sys
  qps = tmp_path / "qps.npz"
  np.savez(qps, **{k + str(s): a for s in (1, 2)
                   for k, a in zip(_QP_FIELDS, random_qps(42, 6, 72, 64, seed=s))})
  script = tmp_path / "two_solves.py"
  script.write_text(_TWO_SOLVES.format(qps=str(qps), fields=_QP_FIELDS))
  try:
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=600)
  except subprocess.TimeoutExpired:
    pytest.fail("batched \"auto\" solves hung")
  assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-2000:]


def test_qp_iterations_reach_both_controllers_and_bad_values_are_rejected():
  env = biped.BipedEnv("bruce", biped.EnvConfig(qp_iterations=15))
  assert env.walker.wbc_cfg.iterations == 15
  assert biped.BipedEnv("bruce").walker.wbc_cfg.iterations == 18
  with pytest.raises(ValueError, match="iterations must be >= 1, got 0"):
    biped.BipedEnv("bruce", biped.EnvConfig(qp_iterations=0))


def test_contact_model_reaches_both_controllers_and_bad_values_are_rejected():
  env = biped.BipedEnv("bruce", biped.EnvConfig(contact_model="wrench"))
  assert env.walker.wbc_cfg.contact_model == "wrench"
  assert biped.BipedEnv("bruce").walker.wbc_cfg.contact_model == "points"
  with pytest.raises(ValueError, match="contact_model must be one of"):
    biped.BipedEnv("bruce", biped.EnvConfig(contact_model="patch"))


@pytest.mark.slow
def test_mbc_sees_only_its_filtered_state_on_the_nominal_model(env_beta1, mbc_beta1, monkeypatch):
  """MBC is a deployed controller: every planner and WBC call in `MBC.step` acts on dynamics of
  the filtered noisy state on the nominal model, never on the true state or the true model."""
  env = env_beta1[0]
  mbc, reset = mbc_beta1
  # The batch of test_mbc_steps_are_finite_and_filter_the_noise, so that reset compiles once.
  s = jax.tree.map(lambda x: x[0], reset(jax.random.split(jax.random.PRNGKey(1), 2)))
  made = {}  # id(Dynamics) -> (nominal model?, true qpos?)
  dynamics = env.dynamics

  def recording_dynamics(model, data, qpos, qvel):
    dyn = dynamics(model, data, qpos, qvel)
    made[id(dyn)] = (model is env.mjx_model, qpos is data.qpos)
    return dyn

  pair = env.dynamics_pair  # the env's own (true, base) pass, one forward vmapped over both

  def recording_pair(params, data, qpos, qvel, qpos_n, qvel_n):
    dyn_true, dyn_base = pair(params, data, qpos, qvel, qpos_n, qvel_n)
    made[id(dyn_true)] = (False, qpos is data.qpos)
    made[id(dyn_base)] = (True, qpos_n is data.qpos)
    return dyn_true, dyn_base

  planned, controlled = [], []
  plan, tick_controller = walking.WalkingController.plan, tick_lib.Tick.controller
  monkeypatch.setattr(env, "dynamics", recording_dynamics)
  monkeypatch.setattr(env, "dynamics_pair", recording_pair)
  monkeypatch.setattr(walking.WalkingController, "plan",
                      lambda self, p, dyn, c, t: (planned.append(made[id(dyn)]),
                                                  plan(self, p, dyn, c, t))[1])
  # `Tick` is a frozen dataclass: its controller is patched on the class.
  monkeypatch.setattr(tick_lib.Tick, "controller",
                      lambda self, dyn, refs, mu=None: (
                          controlled.append((made[id(dyn)], mu is None)),
                          tick_controller(self, dyn, refs, mu))[1])
  jax.eval_shape(mbc.step, s, None)
  # The substep (traced once by its fori_loop) plans and controls on the filtered state; the
  # end of the step plans on it again.
  assert planned == [(True, False), (True, False)]
  # Then the env's own base (nominal model, noisy state) and oracle (true model and state, the
  # true friction) torques, which MBC does not apply but the env's info still carries.
  assert controlled == [((True, False), True), ((True, False), True), ((False, True), False)]


@pytest.mark.slow
def test_mbc_steps_are_finite_and_filter_the_noise(mbc_beta1):
  mbc, reset = mbc_beta1
  s = reset(jax.random.split(jax.random.PRNGKey(2), 2))
  step = jax.jit(jax.vmap(lambda state: mbc.step(state, None)))
  for _ in range(2):
    s = step(s)
  for x in (s.obs["state"], s.reward, s.info["mbc_qpos"], s.info["mbc_fifo"]):
    assert np.all(np.isfinite(np.asarray(x)))
  assert not np.any(np.asarray(s.done))
  # The filtered estimate tracks the true state but is not it (sensor noise, filter lag).
  gap = np.abs(np.asarray(s.info["mbc_qpos"]) - np.asarray(s.data.qpos))[:, 7:]
  assert 0 < gap.max() < 0.05
  np.testing.assert_allclose(np.asarray(s.info["time"]), 2 * biped.CTRL_DT, atol=1e-6)


def test_mbc_filter_time_constant_comes_from_the_config_and_is_validated(monkeypatch):
  env = biped.BipedEnv("kangaroo", biped.EnvConfig(mbc_filter_time_constant=0.02))
  mbc = mbc_lib.MBC(env)
  seen = []
  # What a step filters with (`MBC._step` reads it for its low-pass coefficient).
  monkeypatch.setattr(mbc, "_step", lambda s: seen.append(mbc.filter_time_constant) or s)
  mbc.step("state")
  assert seen == [0.02]
  assert biped.EnvConfig().mbc_filter_time_constant == 0.005
  with pytest.raises(ValueError, match="mbc_filter_time_constant must be >= 0"):
    biped.BipedEnv("kangaroo", biped.EnvConfig(mbc_filter_time_constant=-0.001))
  with pytest.raises(ValueError, match="time constant must be >= 0"):
    mbc_lib.MBC(env, -1.0)
  with pytest.raises(ValueError, match="episode_seconds must be > 0"):
    biped.EnvConfig(episode_seconds=0.0)


def test_wbc_overrides_reach_the_controller_and_the_export_settings():
  """`EnvConfig.wbc_overrides` replaces WBC gains for every controller of the env, is recorded in
  the export settings (JSON lists read back the same) and rejects names and values it cannot use."""
  default = biped.BipedEnv("kangaroo")
  env = biped.BipedEnv("kangaroo", biped.EnvConfig(wbc_overrides=[["k_xi", 2]]))
  assert env.config.wbc_overrides == (("k_xi", 2.0),)
  assert env.walker.wbc_cfg.k_xi == 2.0 and default.walker.wbc_cfg.k_xi == 5.0
  assert env.walker.wbc_cfg.foot_omega == default.walker.wbc_cfg.foot_omega
  settings = export_lib.policy_settings(env)
  assert settings["wbc_overrides"] == [["k_xi", 2.0]]
  assert "wbc_overrides" not in export_lib.policy_settings(default)  # old exports read the same
  rebuilt = biped.BipedEnv("kangaroo",
                           biped.EnvConfig(**export_lib.export_settings({"env": settings})))
  assert rebuilt.walker.wbc_cfg == env.walker.wbc_cfg
  assert rebuilt.config.wbc_overrides == env.config.wbc_overrides
  assert biped.EnvConfig(wbc_overrides={"w_com": 3.0}).wbc_overrides == (("w_com", 3.0),)
  # A name outside the tunable fields: train.config.pairs now says "is not one of (<the
  # tunable fields>)" where train/env.py said "is not a tunable WBC field".
  for bad, match in [((("com_height", 1.0),), "'com_height' is not one of"),
                     ((("k_xi", -1.0),), ">= 0"),
                     ((("k_xi", float("nan")),), ">= 0"), ((("k_xi", "x"),), ">= 0"),
                     ((("k_xi", 1.0), ("k_xi", 2.0)), "twice"), (("k_xi",), "pairs"),
                     ("k_xi=2", "pairs")]:
    with pytest.raises(ValueError, match=match):
      biped.EnvConfig(wbc_overrides=bad)
  assert biped.parse_wbc_overrides("k_xi=2, w_com=3") == (("k_xi", 2.0), ("w_com", 3.0))
  assert biped.parse_wbc_overrides("") == ()
  with pytest.raises(ValueError, match="name=value"):
    biped.parse_wbc_overrides("k_xi")
  from train import evaluate
  with pytest.raises(SystemExit, match="^error: .*'foo' is not one of"):
    evaluate.main(["--wbc", "foo=1"])
  with pytest.raises(SystemExit, match="^error: --wbc applies to scripted policies"):
    evaluate.main(["--wbc", "k_xi=1", "--checkpoint", "nowhere"])
