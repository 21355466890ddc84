"""Each loss term against a hand computation (numpy, float64)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import config as config_lib
from train import losses
from train import networks as networks_lib
from train import ppo as ppo_lib
from train.envs import point_mass


def _gae_reference(truncation, termination, rewards, values, bootstrap, lam, gamma):
  """Textbook backward recursion, one env at a time, with Brax's auto-reset masking."""
  T, B = rewards.shape
  vs = np.zeros((T, B))
  adv = np.zeros((T, B))
  for b in range(B):
    acc = 0.0
    next_v = bootstrap[b]
    for t in reversed(range(T)):
      v_next = values[t + 1, b] if t + 1 < T else bootstrap[b]
      keep = 1.0 - truncation[t, b]
      nonterminal = 1.0 - termination[t, b]
      delta = (rewards[t, b] + gamma * nonterminal * v_next - values[t, b]) * keep
      acc = delta + gamma * nonterminal * keep * lam * acc
      vs[t, b] = acc + values[t, b]
    for t in range(T):
      vs_next = vs[t + 1, b] if t + 1 < T else bootstrap[b]
      adv[t, b] = ((rewards[t, b] + gamma * (1.0 - termination[t, b]) * vs_next - values[t, b])
                   * (1.0 - truncation[t, b]))
  return vs, adv


def test_gae_matches_reference():
  rng = np.random.default_rng(0)
  T, B = 6, 3
  rewards = rng.normal(size=(T, B))
  values = rng.normal(size=(T, B))
  bootstrap = rng.normal(size=(B,))
  termination = np.zeros((T, B))
  truncation = np.zeros((T, B))
  termination[2, 0] = 1.0
  truncation[4, 1] = 1.0
  vs, adv = losses.compute_gae(*(jnp.asarray(x, jnp.float32) for x in
                                 (truncation, termination, rewards, values, bootstrap)),
                               lambda_=0.9, discount=0.95)
  ref_vs, ref_adv = _gae_reference(truncation, termination, rewards, values, bootstrap, 0.9, 0.95)
  np.testing.assert_allclose(vs, ref_vs, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(adv, ref_adv, rtol=1e-5, atol=1e-5)
  # With lambda = 1 and no episode ends, vs is the discounted return bootstrapped at T.
  vs1, _ = losses.compute_gae(jnp.zeros((T, 1)), jnp.zeros((T, 1)),
                              jnp.asarray(rewards[:, :1], jnp.float32),
                              jnp.asarray(values[:, :1], jnp.float32),
                              jnp.asarray(bootstrap[:1], jnp.float32), 1.0, 0.95)
  ret = bootstrap[0]
  for t in reversed(range(T)):
    ret = rewards[t, 0] + 0.95 * ret
  assert float(vs1[0, 0]) == pytest.approx(ret, rel=1e-5)


def test_clipped_surrogate_by_hand():
  # rho = e^(logp - logp_old): 1.5 (A > 0: clipped to 1.2), 0.5 (A < 0: unclipped min is
  # clip(0.5) * A = 0.8 * A ... min(0.5 A, 0.8 A) with A = -1 -> -0.8), 1.0 (A = 2).
  logp = jnp.log(jnp.array([[1.5, 0.5, 1.0]]))
  old = jnp.zeros((1, 3))
  adv = jnp.array([[1.0, -1.0, 2.0]])
  expected = -np.mean([min(1.5 * 1.0, 1.2 * 1.0), min(0.5 * -1.0, 0.8 * -1.0), 2.0])
  got = losses.clipped_surrogate_loss(logp, old, adv, clipping_epsilon=0.2)
  assert float(got) == pytest.approx(expected, rel=1e-6)
  assert float(got) == pytest.approx(-(1.2 - 0.8 + 2.0) / 3, rel=1e-6)


def test_value_loss_and_entropy_by_hand():
  v = jnp.array([[1.0, 2.0], [0.0, -1.0]])
  target = jnp.array([[0.0, 2.0], [3.0, -1.0]])
  assert float(losses.value_loss(v, target)) == pytest.approx((1 + 0 + 9 + 0) / 4)
  log_std = jnp.log(jnp.array([[[0.5, 2.0]]]))
  h = 0.5 * math.log(2 * math.pi * math.e * 0.25) + 0.5 * math.log(2 * math.pi * math.e * 4.0)
  assert float(losses.entropy(log_std)) == pytest.approx(h, rel=1e-6)


def test_supervised_loss_is_gaussian_nll_of_target():
  """Eq. 8 by hand: -log N(target; mean, std^2), summed over joints, averaged over [T, B]."""
  mean = jnp.array([[[0.0, 1.0]], [[2.0, -1.0]]])         # [T=2, B=1, nu=2]
  std = np.array([0.5, 2.0])
  log_std = jnp.broadcast_to(jnp.log(jnp.asarray(std)), mean.shape)
  target = jnp.array([[[0.5, 1.0]], [[2.0, 3.0]]])

  def nll(x, m, s):
    return 0.5 * ((x - m) / s) ** 2 + math.log(s) + 0.5 * math.log(2 * math.pi)

  by_hand = np.mean([nll(0.5, 0.0, 0.5) + nll(1.0, 1.0, 2.0),
                     nll(2.0, 2.0, 0.5) + nll(3.0, -1.0, 2.0)])
  got = losses.supervised_loss(mean, log_std, target)
  assert float(got) == pytest.approx(by_hand, rel=1e-6)
  assert float(losses.total_loss(jnp.array(2.0), got, w_rl=1.0, w_sup=10.0)) == pytest.approx(
      2.0 + 10.0 * by_hand, rel=1e-6)


def test_sup_target_residual_and_direct():
  info = {"oracle_torque": jnp.array([3.0, -1.0]), "base_torque": jnp.array([1.0, 1.0])}
  np.testing.assert_allclose(ppo_lib.sup_target(info, residual=True), [2.0, -2.0])
  np.testing.assert_allclose(ppo_lib.sup_target(info, residual=False), [3.0, -1.0])


def _tiny_rollout(T=4, B=2, obs_size=3, priv_size=5, nu=2, seed=0):
  k = iter(jax.random.split(jax.random.PRNGKey(seed), 10))
  tr = losses.Transition(
      obs={"state": jax.random.normal(next(k), (T, B, obs_size)),
           "privileged_state": jax.random.normal(next(k), (T, B, priv_size))},
      action=jax.random.normal(next(k), (T, B, nu)),
      reward=jax.random.normal(next(k), (T, B)),
      termination=jnp.zeros((T, B)).at[1, 0].set(1.0),
      truncation=jnp.zeros((T, B)),
      episode_start=jnp.zeros((T, B)).at[2, 0].set(1.0),
      behavior_log_prob=-2.0 + 0.1 * jax.random.normal(next(k), (T, B)),
      sup_target=jax.random.normal(next(k), (T, B, nu)))
  boot = {"state": jax.random.normal(next(k), (B, obs_size)),
          "privileged_state": jax.random.normal(next(k), (B, priv_size))}
  return tr, boot


@pytest.mark.slow
def test_compute_loss_combines_terms_per_eq9():
  """compute_loss = w_rl (L_clip + c_v L_V - c_e H) + w_sup L_sup, each term recomputed here."""
  net_cfg = networks_lib.NetworkConfig(lstm_sizes=(4, 4), policy_hidden_sizes=(8,),
                                       value_hidden_sizes=(8,))
  nets = networks_lib.make_networks(net_cfg, {"state": (3,), "privileged_state": (5,)}, 2,
                                    [2.0, 3.0])
  params = networks_lib.init_params(nets, jax.random.PRNGKey(1))
  norm = {"state": networks_lib.init_statistics(3),
          "privileged_state": networks_lib.init_statistics(5)}
  tr, boot = _tiny_rollout()
  rollout = losses.Rollout(tr, networks_lib.init_carry(net_cfg, (2,)), boot)
  cfg = ppo_lib.make_config("bor", normalize_advantage=False, entropy_cost=0.01,
                            value_cost=0.5, discounting=0.9, gae_lambda=0.8)
  # `compute_loss` takes its value targets and advantages from `with_targets`; from the critic in
  # `p` itself they are the ones recomputed below.
  loss_fn = lambda c: jax.jit(lambda p: losses.compute_loss(
      p, norm, losses.with_targets(p, norm, rollout, nets, c), nets, c))
  loss, m = loss_fn(cfg)(params)

  mean, log_std = losses.replay_policy(nets, params["policy"], tr.obs["state"],
                                       tr.episode_start, rollout.initial_carry)
  values = nets.critic.apply(params["value"], tr.obs["privileged_state"])
  boot_v = nets.critic.apply(params["value"], boot["privileged_state"])
  vs, adv = _gae_reference(*(np.asarray(x, np.float64) for x in
                             (tr.truncation, tr.termination, tr.reward, values, boot_v)), 0.8, 0.9)
  logp = np.asarray(networks_lib.gaussian_log_prob(tr.action, mean, log_std), np.float64)
  rho = np.exp(logp - np.asarray(tr.behavior_log_prob))
  l_clip = -np.mean(np.minimum(rho * adv, np.clip(rho, 0.8, 1.2) * adv))
  l_v = np.mean((np.asarray(values) - vs) ** 2)
  std = np.exp(np.asarray(log_std, np.float64))
  h = np.mean(np.sum(np.log(std) + 0.5 * np.log(2 * np.pi * np.e), axis=-1))
  z = (np.asarray(tr.sup_target) - np.asarray(mean)) / std
  l_sup = np.mean(np.sum(0.5 * z ** 2 + np.log(std) + 0.5 * np.log(2 * np.pi), axis=-1))
  l_rl = l_clip + 0.5 * l_v - 0.01 * h
  for key, ref in (("loss/policy", l_clip), ("loss/value", l_v), ("loss/entropy", h),
                   ("loss/sup", l_sup), ("loss/rl", l_rl)):
    assert float(m[key]) == pytest.approx(ref, rel=1e-4, abs=1e-5), key
  assert float(loss) == pytest.approx(1.0 * l_rl + 10.0 * l_sup, rel=1e-4)

  # il: w_rl = 0 leaves only the supervised term; resrl: w_sup = 0 only the RL term.
  il = dataclasses.replace(cfg, w_rl=0.0)
  assert float(loss_fn(il)(params)[0]) == pytest.approx(
      10.0 * l_sup, rel=1e-4)
  rl = dataclasses.replace(cfg, w_sup=0.0)
  assert float(loss_fn(rl)(params)[0]) == pytest.approx(
      l_rl, rel=1e-4, abs=1e-5)


def test_method_presets_and_overrides():
  assert ppo_lib.make_config("bor").residual and ppo_lib.make_config("bor").w_sup == 10.0
  assert ppo_lib.make_config("bor").w_rl == 1.0
  direct = ppo_lib.make_config("or")
  assert not direct.residual and direct.w_sup == 10.0 and direct.w_rl == 1.0
  resrl = ppo_lib.make_config("resrl")
  assert resrl.residual and resrl.w_sup == 0.0 and resrl.w_rl == 1.0
  il = ppo_lib.make_config("il")
  assert il.residual and il.w_rl == 0.0 and il.w_sup == 10.0
  cfg = ppo_lib.make_config("bor", **{"w_sup": "2.5", "network.lstm_sizes": "32,16",
                                      "normalize_observations": "false", "num_envs": "64",
                                      "env.beta": "0.5"})
  assert cfg.w_sup == 2.5 and cfg.network.lstm_sizes == (32, 16)
  assert cfg.normalize_observations is False and cfg.num_envs == 64
  assert cfg.env == point_mass.PointMassConfig(beta=0.5)
  assert ppo_lib.config_from_dict(ppo_lib.config_to_dict(cfg)) == cfg
  with pytest.raises(config_lib.ConfigError):
    ppo_lib.make_config("bor", not_a_field=1)
  with pytest.raises(config_lib.ConfigError):
    ppo_lib.make_config("dagger")


@pytest.mark.slow
def test_fixed_targets_match_in_loss_targets_at_the_same_critic_and_stay_fixed():
  """`with_targets` computes GAE once; at the critic it used, the loss equals the in-loss (Brax)
  form, and with another critic the stored targets, not the new critic's, enter the loss."""
  net_cfg = networks_lib.NetworkConfig(lstm_sizes=(4, 4), policy_hidden_sizes=(8,),
                                       value_hidden_sizes=(8,))
  nets = networks_lib.make_networks(net_cfg, {"state": (3,), "privileged_state": (5,)}, 2,
                                    [2.0, 3.0])
  params = networks_lib.init_params(nets, jax.random.PRNGKey(1))
  other = networks_lib.init_params(nets, jax.random.PRNGKey(2))
  norm = {"state": networks_lib.init_statistics(3),
          "privileged_state": networks_lib.init_statistics(5)}
  tr, boot = _tiny_rollout()
  rollout = losses.Rollout(tr, networks_lib.init_carry(net_cfg, (2,)), boot)
  cfg = ppo_lib.make_config("bor", normalize_advantage=False, discounting=0.9, gae_lambda=0.8)
  fixed = losses.with_targets(params, norm, rollout, nets, cfg)
  assert fixed.transitions.advantage.shape == (4, 2)

  def in_loss(p):
    """The in-loss (Brax) form, which `compute_loss` no longer computes itself: targets from the
    critic in `p`, through `compute_gae`."""
    clip = nets.config.obs_clip
    value = lambda x: nets.critic.apply(
        p["value"], networks_lib.normalize(norm["privileged_state"], x, clip))
    vs, adv = losses.compute_gae(tr.truncation, tr.termination, tr.reward * cfg.reward_scaling,
                                 value(tr.obs["privileged_state"]),
                                 value(boot["privileged_state"]), cfg.gae_lambda,
                                 cfg.discounting)
    own = rollout._replace(transitions=tr._replace(value_target=vs, advantage=adv))
    return losses.compute_loss(p, norm, own, nets, cfg)

  l_brax, m_brax = in_loss(params)
  l_fixed, m_fixed = losses.compute_loss(params, norm, fixed, nets, cfg)
  assert float(l_fixed) == pytest.approx(float(l_brax), rel=1e-6)
  # A different critic: the value loss is measured against the stored targets.
  moved = {"policy": params["policy"], "value": other["value"]}
  _, m_moved = losses.compute_loss(moved, norm, fixed, nets, cfg)
  v_new = nets.critic.apply(other["value"], tr.obs["privileged_state"])
  ref = np.mean((np.asarray(v_new) - np.asarray(fixed.transitions.value_target)) ** 2)
  assert float(m_moved["loss/value"]) == pytest.approx(ref, rel=1e-5)
  _, m_moved_brax = in_loss(moved)
  assert abs(float(m_moved_brax["loss/value"]) - ref) > 1e-3
