"""Recurrent bookkeeping: wrappers, carry resets at episode starts, stored initial carries."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import losses
from train import networks as networks_lib
from train import ppo as ppo_lib
from train import wrappers


class ClockEnv:
  """Terminates after a random length L in {2, ..., 6} drawn at each reset.

  obs["state"] = [t, L, noise]; base_torque = [L], oracle_torque = [L + 1] tag the episode.
  """
  action_size = 1
  observation_size = {"state": (3,), "privileged_state": (3,)}
  action_scale = jnp.ones((1,))

  def _obs(self, t, length, key):
    o = jnp.stack([t, length, jax.random.normal(key, ())])
    return {"state": o, "privileged_state": o}

  def reset(self, rng, level=None):
    """`level` (optional, traced): kept in info["level"], as `BipedEnv.reset(rng, beta)` keeps β."""
    k_len, k_obs, rng = jax.random.split(rng, 3)
    length = jax.random.randint(k_len, (), 2, 7).astype(jnp.float32)
    t = jnp.zeros(())
    info = {"base_torque": length[None], "oracle_torque": length[None] + 1.0, "rng": rng}
    if level is not None:
      info["level"] = jnp.asarray(level, jnp.float32)
    return wrappers.State(
        data={"t": t, "length": length}, obs=self._obs(t, length, k_obs), reward=jnp.zeros(()),
        done=jnp.zeros(()), metrics={"clock": jnp.zeros(())}, info=info)

  def step(self, state, action):
    rng, key = jax.random.split(state.info["rng"])
    t = state.data["t"] + 1.0
    length = state.data["length"]
    return state.replace(data={"t": t, "length": length}, obs=self._obs(t, length, key),
                         reward=1.0 + 0.0 * action[0], done=(t >= length).astype(jnp.float32),
                         metrics={"clock": t}, info=dict(state.info, rng=rng))


@pytest.mark.parametrize("full_reset", [True, False])
def test_wrappers_truncation_and_auto_reset(full_reset):
  env = wrappers.wrap_for_training(ClockEnv(), episode_length=4, full_reset=full_reset)
  B = 8
  state = env.reset(jax.random.split(jax.random.PRNGKey(0), B))
  step = jax.jit(env.step)
  t_prev = np.asarray(state.obs["state"][:, 0])
  len_prev = np.asarray(state.obs["state"][:, 1])
  n_term = n_trunc = 0
  lengths = [{l} for l in len_prev.tolist()]
  for _ in range(30):
    state = step(state, jnp.zeros((B, 1)))
    done = np.asarray(state.done)
    trunc = np.asarray(state.info["truncation"])
    t_run = t_prev + 1
    terminated = t_run >= len_prev
    time_up = t_run >= 4
    np.testing.assert_array_equal(done, (terminated | time_up).astype(np.float32))
    np.testing.assert_array_equal(trunc, (time_up & ~terminated).astype(np.float32))
    ep = state.info["episode_metrics"]
    np.testing.assert_array_equal(np.asarray(ep["length"])[done > 0], t_run[done > 0])
    np.testing.assert_array_equal(np.asarray(ep["return"])[done > 0], t_run[done > 0])
    obs = np.asarray(state.obs["state"])
    # A finished env already shows the new episode: t = 0, and its info matches its obs.
    np.testing.assert_array_equal(obs[done > 0, 0], 0.0)
    np.testing.assert_array_equal(np.asarray(state.info["base_torque"])[:, 0], obs[:, 1])
    np.testing.assert_array_equal(np.asarray(state.info["oracle_torque"])[:, 0], obs[:, 1] + 1)
    np.testing.assert_array_equal(np.asarray(state.info["steps"]), obs[:, 0])
    n_term += int(np.sum(done * (1 - trunc)))
    n_trunc += int(np.sum(trunc))
    t_prev, len_prev = obs[:, 0], obs[:, 1]
    for b in range(B):
      lengths[b].add(float(len_prev[b]))
  assert n_term > 5 and n_trunc > 5
  # A full reset draws a new episode (new L); otherwise an env replays its first episode.
  distinct = max(len(x) for x in lengths)
  assert distinct > 1 if full_reset else distinct == 1


def test_extra_reset_arguments_pass_through_the_wrappers_and_outlive_auto_resets():
  env = wrappers.wrap_for_training(ClockEnv(), episode_length=4)
  keys = jax.random.split(jax.random.PRNGKey(0), 6)
  reset = jax.jit(env.reset)
  step = jax.jit(env.step)
  for level in (0.5, 1.5):  # one program serves both levels
    state = reset(keys, jnp.float32(level))
    dones = 0.0
    for _ in range(12):
      np.testing.assert_array_equal(np.asarray(state.info["level"]), level)
      state = step(state, jnp.zeros((6, 1)))
      dones += float(jnp.sum(state.done))
    assert dones >= 6  # every env restarted at least once, and kept its level
  assert reset._cache_size() == 1
  full = wrappers.wrap_for_training(ClockEnv(), episode_length=4, full_reset=True)
  with pytest.raises(ValueError, match="full_reset=True"):
    full.reset(keys, 1.0)


def _tiny_ppo(**overrides):
  settings = {"num_envs": 4, "unroll_length": 7, "num_minibatches": 2, "episode_length": 5,
              "full_reset": True, "network.lstm_sizes": (4,),
              "network.policy_hidden_sizes": (4,), "network.value_hidden_sizes": (4,)}
  cfg = ppo_lib.make_config("bor", **{**settings, **overrides})
  return ppo_lib.make_ppo(ClockEnv(), cfg), cfg


def test_a_host_stepped_rollout_computes_the_scans_rollout():
  """`rollout_loop="host"` (T calls of one env step, then a stacking program) gives the scan's
  rollout, states and stats, jitted or compiled ahead of time as the trainer does, and the same
  update from them."""
  from train import trainer  # pylint: disable=import-outside-toplevel
  (scan, cfg), (host, _) = _tiny_ppo(), _tiny_ppo(rollout_loop="host")
  assert scan.host_rollout is None and host.host_rollout is not None
  ts = scan.init(jax.random.PRNGKey(0))
  ts = ts.replace(params={**ts.params,
                          "policy": jax.tree.map(lambda x: 3.0 * x, ts.params["policy"])})
  rs = scan.reset(jax.random.PRNGKey(1))
  close = lambda a, b: jax.tree.map(
      lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6,
                                              atol=1e-6), a, b)
  want_rs = rs
  compiled = trainer.compile_steps(host, ts, rs)
  for _ in range(2):  # the second starts mid-episode, from non-zero carries
    want, want_rs2, want_stats = scan.rollout_step(ts, want_rs)
    got = host.rollout_step(ts, want_rs)
    given = jax.tree.map(jnp.copy, want_rs)
    got_c = compiled[0](ts, given)
    # The compiled step takes the env state as donated (the jitted one keeps it): XLA reuses
    # the buffers of its data (those of a few scalar fields, which other outputs of the same
    # shape take, may stay), never those of the carry or the episode starts.
    assert all(x.is_deleted() for x in jax.tree.leaves(given.env_state.data))
    assert not any(x.is_deleted() for x in jax.tree.leaves((given.carry, given.episode_start)))
    assert not any(x.is_deleted() for x in jax.tree.leaves(want_rs))
    for g in (got, got_c):
      assert jax.tree.structure(g) == jax.tree.structure((want, want_rs2, want_stats))
      close(g, (want, want_rs2, want_stats))
    assert float(want_stats["done"]) > 0  # episodes ended inside the rollout
    want_rs = want_rs2
  # Different keys give a different rollout (so the comparison above can fail).
  other = host.rollout_step(ts.replace(rng=jax.random.PRNGKey(5)), rs)[0]
  assert not np.allclose(other.transitions.action, scan.rollout_step(ts, rs)[0].transitions.action)
  ts_scan, m_scan = scan.update_step(ts, *scan.rollout_step(ts, rs)[::2])
  ts_host, m_host = compiled[1](ts, *compiled[0](ts, jax.tree.map(jnp.copy, rs))[::2])
  close(m_host, m_scan)
  close(ts_host.params, ts_scan.params)


@pytest.mark.slow
def test_carry_resets_exactly_at_episode_starts_and_stored_carries_align():
  ppo, cfg = _tiny_ppo()
  ts = ppo.init(jax.random.PRNGKey(0))
  # Non-trivial weights so the carry matters.
  params = jax.tree.map(lambda x: x * 4.0 + 0.3, ts.params["policy"])
  norm = ts.normalizer
  unroll = jax.jit(ppo.unroll)
  rs = ppo.reset(jax.random.PRNGKey(1))
  r1, rs, _ = unroll(params, norm, rs, jax.random.PRNGKey(2))
  r2, rs, _ = unroll(params, norm, rs, jax.random.PRNGKey(3))
  T, B = cfg.unroll_length, cfg.num_envs
  cat = lambda f: np.concatenate([np.asarray(f(r1.transitions)), np.asarray(f(r2.transitions))])
  obs, action = cat(lambda t: t.obs["state"]), cat(lambda t: t.action)
  logp_stored, start = cat(lambda t: t.behavior_log_prob), cat(lambda t: t.episode_start)
  done = cat(lambda t: t.termination + t.truncation)

  # Episode starts: step 0, then exactly the steps after a done; and t = 0 in the obs there.
  expected_start = np.concatenate([np.ones((1, B)), done[:-1]])
  np.testing.assert_array_equal(start, expected_start)
  np.testing.assert_array_equal(obs[:, :, 0] == 0.0, start > 0)
  assert np.sum(start[1:T]) >= 2 and np.sum(start[T + 1:]) >= 2  # boundaries inside sequences

  apply = jax.jit(ppo.networks.actor.apply)
  zero = networks_lib.init_carry(cfg.network)
  for b in range(B):
    carry = zero
    for t in range(2 * T):
      if t == 0 or done[t - 1, b]:
        carry = zero
      if t == T:  # the stored initial carry of the 2nd sequence is the carry step T consumed
        for got, want in zip(jax.tree.leaves(r2.initial_carry), jax.tree.leaves(carry)):
          np.testing.assert_allclose(np.asarray(got)[b], np.asarray(want), rtol=1e-5, atol=1e-6)
      carry, mean, log_std = apply(params, carry, jnp.asarray(obs[t, b]))
      logp = networks_lib.gaussian_log_prob(jnp.asarray(action[t, b]), mean, log_std)
      np.testing.assert_allclose(float(logp), logp_stored[t, b], rtol=1e-5, atol=1e-5)
  for leaf in jax.tree.leaves(r1.initial_carry):
    np.testing.assert_array_equal(np.asarray(leaf), 0.0)

  # The loss's replay from the stored carry reproduces the behaviour log-probs (ratio = 1) ...
  for r in (r1, r2):
    mean, log_std = losses.replay_policy(ppo.networks, params, r.transitions.obs["state"],
                                         r.transitions.episode_start, r.initial_carry)
    logp = networks_lib.gaussian_log_prob(r.transitions.action, mean, log_std)
    np.testing.assert_allclose(logp, r.transitions.behavior_log_prob, rtol=1e-5, atol=1e-5)
    # A fully unrolled replay (`PPOConfig.replay_unroll`) is the same computation.
    unrolled = losses.replay_policy(ppo.networks, params, r.transitions.obs["state"],
                                    r.transitions.episode_start, r.initial_carry, unroll=T)
    np.testing.assert_allclose(unrolled[0], mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(unrolled[1], log_std, rtol=1e-5, atol=1e-6)
  # ... and would not without the resets (so the check above can fail).
  mean, log_std = losses.replay_policy(ppo.networks, params, r2.transitions.obs["state"],
                                       jnp.zeros((T, B)), r2.initial_carry)
  logp = networks_lib.gaussian_log_prob(r2.transitions.action, mean, log_std)
  assert float(jnp.max(jnp.abs(logp - r2.transitions.behavior_log_prob))) > 1e-3


@pytest.mark.slow
def test_minibatches_shuffle_envs_not_time():
  """Each minibatch holds whole T-step sequences of distinct envs, with their own carries."""
  ppo, cfg = _tiny_ppo(num_envs=8, num_minibatches=4)
  ts = ppo.init(jax.random.PRNGKey(0))
  rs = ppo.reset(jax.random.PRNGKey(1))
  r, _, _ = jax.jit(ppo.unroll)(ts.params["policy"], ts.normalizer, rs, jax.random.PRNGKey(2))
  # Give each env a distinct carry and bootstrap obs so we can follow it.
  tag = jnp.arange(cfg.num_envs, dtype=jnp.float32)
  r = r._replace(initial_carry=jax.tree.map(lambda x: x + tag[:, None], r.initial_carry),
                 bootstrap_obs={k: v.at[:, 0].set(tag) for k, v in r.bootstrap_obs.items()})
  T, B, M = cfg.unroll_length, cfg.num_envs, cfg.num_minibatches
  seen = set()
  for seed in range(3):
    mb = ppo_lib.shuffle_minibatches(r, jax.random.PRNGKey(seed), M)
    obs = np.asarray(mb.transitions.obs["state"])
    assert obs.shape == (M, T, B // M, 3)
    envs = np.asarray(mb.bootstrap_obs["state"][..., 0]).astype(int)  # [M, B / M]
    assert sorted(envs.ravel().tolist()) == list(range(B))
    seen.add(tuple(envs.ravel().tolist()))
    for m in range(M):
      for j, b in enumerate(envs[m]):
        # The whole [T] sequence of env b, in time order, and its carry, moved together.
        np.testing.assert_array_equal(obs[m, :, j], np.asarray(r.transitions.obs["state"][:, b]))
        np.testing.assert_array_equal(np.asarray(mb.transitions.action[m, :, j]),
                                      np.asarray(r.transitions.action[:, b]))
        for leaf in jax.tree.leaves(mb.initial_carry):
          np.testing.assert_array_equal(np.asarray(leaf[m, j]), float(b))
  assert len(seen) == 3  # different keys, different env orders


@pytest.mark.slow
@pytest.mark.parametrize("supervision", ["joint", "phased"])
def test_first_gradient_step_sees_ratio_one(supervision):
  """End to end: with one epoch of one minibatch the loss replays the exact behaviour policy
  (same params, same normalizer, same carries), so the PPO ratio is 1 everywhere; in the phased
  update the PPO phase comes first, and the supervised phase after it moves the policy."""
  ppo, cfg = _tiny_ppo(num_minibatches=1, num_updates_per_batch=1, supervision=supervision)
  ts = ppo.init(jax.random.PRNGKey(0))
  ts = ts.replace(params={**ts.params,
                          "policy": jax.tree.map(lambda x: 3.0 * x, ts.params["policy"])})
  rs = ppo.reset(jax.random.PRNGKey(1))
  for _ in range(3):  # later updates have non-trivial normalizer statistics and carries
    ts, rs, metrics = ppo.training_step(ts, rs)
    assert abs(float(metrics["policy/approx_kl"])) < 1e-5
    assert float(metrics["policy/clip_fraction"]) == 0.0
    if supervision == "phased":  # its one step starts where the PPO step left the policy
      assert float(metrics["sup/kl"]) > 0.0
  assert float(ts.normalizer["state"].count) == 3 * cfg.num_envs * cfg.unroll_length
