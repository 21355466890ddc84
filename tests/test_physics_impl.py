"""The env's physics on MuJoCo Warp (`EnvConfig.impl="warp"`) against MJX's JAX implementation.

The trajectory tests run wherever the `warp-lang` package is installed (MuJoCo Warp also runs on
a CPU, slowly) and are skipped, saying so, where it is not; the config checks run everywhere.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import config as config_lib
from train import evaluator
from train import ppo as ppo_lib
from train import wrappers
from train.envs import biped

WARP = biped.warp_missing()
needs_warp = pytest.mark.skipif(WARP is not None, reason=f"MuJoCo Warp not available: {WARP}")
B = 4


def test_unknown_impl_and_bad_pool_are_config_errors():
  with pytest.raises(ValueError, match=r"EnvConfig.impl must be one of \('jax', 'warp'\)"):
    biped.EnvConfig(impl="cuda")
  with pytest.raises(ValueError, match="EnvConfig.warp_max_envs must be an integer >= 1"):
    biped.EnvConfig(impl="warp", warp_max_envs=0)
  with pytest.raises(config_lib.ConfigError, match="impl must be one of"):
    config_lib.override(ppo_lib.make_config("bor", robot="kangaroo"), {"env.impl": "cuda"})


@pytest.mark.skipif(WARP is None, reason="warp-lang is installed here")
def test_warp_without_its_package_says_what_to_install():
  with pytest.raises(ValueError, match="needs the warp-lang package"):
    biped.BipedEnv("kangaroo", biped.EnvConfig(impl="warp"))


@pytest.fixture(scope="module")
def both():
  """{impl: (env, jitted training reset, jitted training step)} on Kangaroo at β = 1."""
  out = {}
  for impl in ("jax", "warp"):
    env = biped.BipedEnv("kangaroo", biped.EnvConfig(beta=1.0, impl=impl, warp_max_envs=B))
    w = wrappers.wrap_for_training(env, 6)
    out[impl] = env, jax.jit(w.reset), jax.jit(w.step)
  return out


@needs_warp
def test_warp_physics_follows_the_jax_trajectory(both):
  """8 control steps of 4 randomized envs under the base controller (zero residual): the same
  states to 1e-4 and the same rewards to 1e-3, and the auto-reset of an episode of 6 steps
  restarts every env from its first state under both."""
  runs = {}
  for impl, (env, reset, step) in both.items():
    s = reset(jax.random.split(jax.random.PRNGKey(0), B))
    first = np.asarray(s.data.qpos)
    qpos, rewards = [], []
    for _ in range(8):
      s = step(s, jnp.zeros((B, env.action_size)))
      qpos.append(np.asarray(s.data.qpos))
      rewards.append(np.asarray(s.reward))
    runs[impl] = np.stack(qpos), np.stack(rewards), first
  (q_j, r_j, first), (q_w, r_w, _) = runs["jax"], runs["warp"]
  # Measured: up to 2e-5 after 8 steps (float32 contact solvers apart; 1e-6 of perturbation
  # within the JAX implementation grows to 2e-6 over the same steps).
  assert np.abs(q_w[:5] - q_j[:5]).max() < 1e-4
  np.testing.assert_allclose(r_w[:5], r_j[:5], rtol=1e-3)
  # Step 6 ends the episodes (time limit); the state after it is the first state again.
  np.testing.assert_allclose(q_w[5], first, atol=1e-6)
  np.testing.assert_allclose(q_j[5], first, atol=1e-6)
  assert np.isfinite(q_w).all()


@needs_warp
def test_warp_env_evaluates_like_jax_and_rejects_a_batch_beyond_its_pool(both):
  """The evaluator (episodes batched, a finished episode frozen on its first state) gives the
  JAX implementation's returns on Warp; batches beyond the contact pool are refused."""
  zero = lambda env: evaluator.Policy(
      init=lambda: (), step=lambda params, carry, s: ((), jnp.zeros((env.action_size,))))
  returns = {}
  for impl in ("jax", "warp"):
    env = both[impl][0]
    run = evaluator.make_evaluator(env, zero(env), num_episodes=2, episode_length=5)
    returns[impl] = np.asarray(run(None, jax.random.PRNGKey(3)).reward)
  np.testing.assert_allclose(returns["warp"], returns["jax"], rtol=1e-3)
  env = both["warp"][0]
  with pytest.raises(ValueError, match="takes at most 4"):
    evaluator.make_evaluator(env, zero(env), num_episodes=B + 1, episode_length=4)
  cfg = ppo_lib.make_config("bor", robot="kangaroo", num_envs=8, num_minibatches=2)
  with pytest.raises(ValueError, match="exceeds the env's batch limit 4"):
    ppo_lib.make_ppo(env, cfg)


@needs_warp
def test_mbc_on_warp_follows_jax():
  """MBC (the controller at 1 kHz, its own physics loop) on Warp: 5 control steps of 2 envs
  within 1e-4 of the JAX implementation (measured: 9e-6), the same rewards to 1e-3."""
  from train.envs import mbc  # pylint: disable=g-import-not-at-top
  runs = {}
  for impl in ("jax", "warp"):
    env = mbc.MBC(biped.BipedEnv("kangaroo", biped.EnvConfig(beta=1.0, impl=impl,
                                                             warp_max_envs=2)))
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    s = reset(jax.random.split(jax.random.PRNGKey(0), 2))
    for _ in range(5):
      s = step(s, jnp.zeros((2, env.action_size)))
    runs[impl] = np.asarray(s.data.qpos), np.asarray(s.reward)
  assert np.abs(runs["warp"][0] - runs["jax"][0]).max() < 1e-4
  np.testing.assert_allclose(runs["warp"][1], runs["jax"][1], rtol=1e-3)


@needs_warp
def test_warp_model_quiets_only_the_solver_limit_warnings(both, caplog):
  """The env's Warp model keeps every overflow warning but the two for reaching the fixed
  solver limits, which every step of a capped model would otherwise print."""
  from mujoco.mjx.third_party import mujoco_warp as mjw  # pylint: disable=g-import-not-at-top
  over = mjw.OverflowType
  env = both["warp"][0]
  bits = int(env.physics_model.opt._impl.warn_overflow)  # pylint: disable=protected-access
  assert bits == int(over.ALL) & ~int(over.ITERATIONS | over.LS_ITERATIONS)
  with caplog.at_level("INFO", logger="train.envs.biped"):
    biped.warp_model(env.mj_model)
  assert "solver limits 8 / 8 iterations" in caplog.text
