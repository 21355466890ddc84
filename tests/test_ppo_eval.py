"""Brax-style periodic evaluation in `train.trainer`, and fresh episode noise under auto-reset."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import envs
from train import evaluator
from train import networks as networks_lib
from train import ppo as ppo_lib
from train import trainer
from train import wrappers
from train.envs import point_mass
from train.wrappers import State

TINY = {"network.lstm_sizes": (16, 16), "network.policy_hidden_sizes": (32,),
        "network.value_hidden_sizes": (32, 32)}


def test_eval_steps_are_evenly_spaced_and_end_at_the_end():
  cfg = ppo_lib.make_config("bor", num_timesteps=3000, num_evals=4)
  assert trainer.eval_steps(cfg) == [0, 1000, 2000, 3000]
  assert trainer.eval_steps(ppo_lib.make_config("bor", num_timesteps=10, num_evals=1)) == [10]
  assert trainer.eval_steps(ppo_lib.make_config("bor", num_evals=0)) == []


@pytest.mark.slow
def test_evaluator_matches_a_hand_rolled_loop():
  """Success, return and the alive-weighted metric means against a plain Python loop."""
  # A weak base drifts past max_position for some starts: mixes successes and terminations.
  env = envs.make("point_mass_oracle",
                  point_mass.PointMassConfig(max_position=1.2, base_gain=0.0, bias=1.5),
                  residual=True)
  cfg = ppo_lib.make_config("bor", num_envs=4, num_minibatches=2, eval_episodes=8,
                            eval_length=15, episode_length=50, **TINY)
  ppo = ppo_lib.make_ppo(env, cfg)
  ts = ppo.init(jax.random.PRNGKey(0))
  key = jax.random.PRNGKey(7)
  out = jax.device_get(evaluator.training_metrics(trainer.make_training_evaluator(
      env, ppo.networks, cfg)((ts.params["policy"], ts.normalizer), key)))

  policy = jax.jit(trainer.make_policy(ppo, ts))
  state = jax.vmap(env.reset)(jax.random.split(key, 8))
  carry = networks_lib.init_carry(cfg.network, (8,))
  alive, ret, err, n_alive = np.ones(8), np.zeros(8), 0.0, 0.0
  for _ in range(15):
    carry, action = policy(carry, state.obs)
    state = jax.vmap(env.step)(state, action)
    ret += alive * np.asarray(state.reward)
    err += float(np.sum(alive * np.asarray(state.metrics["position_error"])))
    n_alive += alive.sum()
    alive = alive * (1.0 - np.asarray(state.done))
  assert 0.0 < alive.mean() < 1.0, "the setup should mix successes and failures"
  np.testing.assert_allclose(out["eval/success"], alive.mean(), atol=1e-6)
  np.testing.assert_allclose(out["eval/return"], ret.mean(), rtol=1e-5)
  np.testing.assert_allclose(out["eval/length"], n_alive / 8, rtol=1e-6)
  np.testing.assert_allclose(out["eval/position_error"], err / n_alive, rtol=1e-5)


@pytest.mark.slow
def test_train_reports_evaluations_with_their_step():
  env = envs.make("point_mass_oracle", residual=True)
  cfg = ppo_lib.make_config("bor", num_envs=4, unroll_length=8, num_minibatches=2,
                            episode_length=20, num_timesteps=4 * 8 * 4, num_evals=3,
                            eval_episodes=4, eval_length=10, **TINY)
  result = trainer.train(env, cfg)
  evals = [(m["eval/env_steps"], m["eval/success"]) for m in result.metrics if "eval/success" in m]
  assert [s for s, _ in evals] == [0, 64, 128]
  assert all(0.0 <= s <= 1.0 for _, s in evals)
  # Training throughput excludes evaluation time, and every update reports it. (An evaluation
  # that finishes after its step's update was logged is a row of its own, with no "update".)
  updates = [m for m in result.metrics if "update" in m]
  assert [m["update"] for m in updates] == [1, 2, 3, 4]
  assert all(m["steps_per_second"] > 0 for m in updates)


class _NoisyCounter:
  """Draws one noise sample per step from info["rng"]; done every 3 steps."""
  action_size = 1
  observation_size = {"state": (1,), "privileged_state": (1,)}

  def reset(self, rng):
    z = jnp.zeros(())
    return State(data={"t": z}, obs={"state": jnp.zeros(1), "privileged_state": jnp.zeros(1)},
                 reward=z, done=z, metrics={}, info={"rng": rng, "noise": z})

  def step(self, state, action):
    rng, key = jax.random.split(state.info["rng"])
    t = state.data["t"] + 1
    return state.replace(data={"t": t}, done=(t % 3 == 0).astype(jnp.float32),
                         info=dict(state.info, rng=rng, noise=jax.random.normal(key)))


def test_auto_reset_continues_the_env_key_so_episodes_differ():
  env = wrappers.AutoResetWrapper(wrappers.EpisodeWrapper(_NoisyCounter(), episode_length=100))
  step = jax.jit(env.step)
  state = env.reset(jax.random.PRNGKey(0))
  noise = []
  for _ in range(9):
    state = step(state, jnp.zeros(1))
    noise.append(float(state.info["noise"]))
  # After each done the data restarts from the first state...
  assert float(state.data["t"]) == 0.0
  # ...but the episodes' noise sequences are not replays of the first.
  episodes = np.reshape(noise, (3, 3))
  assert not np.allclose(episodes[0], episodes[1])
  assert not np.allclose(episodes[1], episodes[2])


@pytest.mark.slow
def test_training_step_compiles_once():
  """The first update must see the same (committed) argument shardings as the later ones; an
  uncommitted initial state used to cost a second full compile (49 s on an H200)."""
  env = envs.make("point_mass_oracle", residual=True)
  cfg = ppo_lib.make_config("bor", num_envs=4, unroll_length=4, num_minibatches=2,
                            episode_length=20, num_timesteps=4 * 4 * 3, **TINY)
  ppo = ppo_lib.make_ppo(env, cfg)
  # A restored state arrives committed to a device while the fresh env state may not be: the mix
  # is what made the second update recompile.
  restored = jax.device_put(jax.device_get(ppo.init(jax.random.PRNGKey(0))), jax.devices()[0])
  result = trainer.train(env, cfg, initial_state=restored, ppo=ppo)
  assert len(result.metrics) == 3
  # `trainer.train` compiles both halves ahead of time (`.lower().compile()`), outside the jit
  # caches, so the same start is replayed through the jitted halves: the restored state as
  # `train` places it, then the states the updates return, hit one compiled program each.
  ts, rs = ppo.place(restored), ppo.reset(jax.random.PRNGKey(1))
  for _ in range(3):
    ts, rs, _ = ppo.training_step(ts, rs)
  assert ppo.rollout_step._cache_size() == 1
  assert ppo.update_step._cache_size() == 1


def test_evaluator_compiles_after_the_first_update(monkeypatch):
  """The evaluator's background compile starts only once both halves of the update are
  compiled and the first update has run (so that neither a cold compile nor a warm load shares
  the first update's time), and the evaluations that fell due meanwhile still run, at their own
  steps. The first update's row splits the time to it; the reset compiles beside the rollout's
  trace."""
  events = []

  class Recording(trainer._BackgroundCompile):  # pylint: disable=protected-access
    def __init__(self, compile_fn, name=""):
      events.append(("start", name))
      super().__init__(compile_fn, name)

    def compiled(self):
      events.append(("compiled", self.name))
      return super().compiled()

  monkeypatch.setattr(trainer, "_BackgroundCompile", Recording)
  env = envs.make("point_mass_oracle", residual=True)
  cfg = ppo_lib.make_config("bor", num_envs=4, num_minibatches=2, unroll_length=8,
                            num_timesteps=64, num_evals=2, eval_episodes=4, eval_length=10,
                            episode_length=20, **TINY)
  result = trainer.train(env, cfg,
                         progress_fn=lambda step, m: events.append(("progress", m.get("update"))))
  assert events.index(("start", "evaluator")) > max(events.index(("compiled", "rollout_step")),
                                                    events.index(("compiled", "update_step")))
  # The fresh state initializes beside the programs' traces and compiles, and the reset compiles
  # while the rollout is traced.
  assert events.index(("start", "init")) < events.index(("start", "rollout_step"))
  assert events.index(("start", "reset")) < events.index(("start", "rollout_step"))
  # The first update's row is reported before the evaluator starts (it ran without it).
  assert events.index(("progress", 1)) < events.index(("start", "evaluator"))
  first = next(m for m in result.metrics if m.get("update") == 1)
  parts = [first[k] for k in ("time/init_s", "time/reset_s", "time/rollout_compile_s",
                              "time/update_compile_s")]
  assert all(0 <= p <= first["time/compile_s"] for p in parts), parts
  assert not any("time/init_s" in m for m in result.metrics if m.get("update") != 1)
  assert [m["eval/env_steps"] for m in result.metrics if "eval/env_steps" in m] == [0, 64]
