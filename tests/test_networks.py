"""Network shapes (the paper's sizes), normalizer, Gaussian helpers and the exported policy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import export as export_lib
from train import networks as networks_lib


def _shapes(tree):
  return jax.tree.map(lambda x: tuple(x.shape), tree)


@pytest.mark.slow
def test_default_network_shapes_match_paper():
  """Actor: LSTM 256 -> LSTM 256 -> 512 ELU -> nu; critic: 512-256-256 -> 1. One forward pass."""
  cfg = networks_lib.NetworkConfig()
  assert cfg.policy == "lstm" and cfg.lstm_sizes == (256, 256)
  assert cfg.policy_hidden_sizes == (512,) and cfg.value_hidden_sizes == (512, 256, 256)
  obs_size, priv_size, nu = 40, 70, 12
  limits = np.linspace(20.0, 120.0, nu)
  nets = networks_lib.make_networks(cfg, {"state": (obs_size,), "privileged_state": (priv_size,)},
                                    nu, limits)
  params = networks_lib.init_params(nets, jax.random.PRNGKey(0))
  pol = params["policy"]["params"]
  # OptimizedLSTMCell keeps input ('i*') and hidden ('h*') kernels per gate.
  assert _shapes(pol["lstm_0"]["ii"]["kernel"]) == (obs_size, 256)
  assert _shapes(pol["lstm_0"]["hi"]["kernel"]) == (256, 256)
  assert _shapes(pol["lstm_1"]["ii"]["kernel"]) == (256, 256)
  assert _shapes(pol["trunk"]["hidden_0"]["kernel"]) == (256, 512)
  assert _shapes(pol["trunk"]["output"]["kernel"]) == (512, nu)
  assert _shapes(pol["log_std"]) == (nu,)
  val = params["value"]["params"]["mlp"]
  assert [_shapes(val[f"hidden_{i}"]["kernel"]) for i in range(3)] == [
      (priv_size, 512), (512, 256), (256, 256)]
  assert _shapes(val["output"]["kernel"]) == (256, 1)

  B = 3
  carry = networks_lib.init_carry(cfg, (B,))
  assert _shapes(carry) == (((B, 256), (B, 256)), ((B, 256), (B, 256)))
  obs = jax.random.normal(jax.random.PRNGKey(1), (B, obs_size))
  new_carry, mean, log_std = nets.actor.apply(params["policy"], carry, obs)
  assert _shapes(new_carry) == _shapes(carry)
  assert mean.shape == (B, nu) and log_std.shape == (B, nu)
  # Initial std = exp(init_log_std) * torque limit; the initial residual is near zero.
  np.testing.assert_allclose(np.exp(log_std[0]), np.exp(cfg.init_log_std) * limits, rtol=1e-5)
  assert float(jnp.max(jnp.abs(mean) / limits)) < 0.1
  v = nets.critic.apply(params["value"], jnp.zeros((B, priv_size)))
  assert v.shape == (B,)


@pytest.mark.slow
def test_mean_scales_with_action_scale():
  cfg = networks_lib.NetworkConfig(policy="mlp", policy_hidden_sizes=(8,))
  obs_sizes = {"state": (3,), "privileged_state": (3,)}
  a = networks_lib.make_networks(cfg, obs_sizes, 2, [1.0, 1.0])
  b = networks_lib.make_networks(cfg, obs_sizes, 2, [10.0, 0.5])
  params = networks_lib.init_params(a, jax.random.PRNGKey(0))
  obs = jnp.array([0.3, -1.0, 2.0])
  _, ma, la = a.actor.apply(params["policy"], (), obs)
  _, mb, lb = b.actor.apply(params["policy"], (), obs)
  np.testing.assert_allclose(mb, ma * jnp.array([10.0, 0.5]), rtol=1e-6)
  np.testing.assert_allclose(lb - la, jnp.log(jnp.array([10.0, 0.5])), rtol=1e-6)


def test_reset_carry_zeroes_only_flagged_envs():
  cfg = networks_lib.NetworkConfig(lstm_sizes=(3, 2))
  carry = jax.tree.map(lambda x: x + 1.0, networks_lib.init_carry(cfg, (4,)))
  out = networks_lib.reset_carry(carry, jnp.array([0.0, 1.0, 0.0, 1.0]), cfg)
  for leaf in jax.tree.leaves(out):
    np.testing.assert_array_equal(leaf[:, 0], [1.0, 0.0, 1.0, 0.0])


def test_running_statistics_match_numpy():
  rng = np.random.default_rng(0)
  a = rng.normal(2.0, 3.0, size=(50, 4))
  b = rng.normal(-1.0, 0.5, size=(7, 3, 4))
  stats = networks_lib.init_statistics(4)
  stats = networks_lib.update_statistics(stats, jnp.asarray(a))
  stats = networks_lib.update_statistics(stats, jnp.asarray(b))
  everything = np.concatenate([a, b.reshape(-1, 4)])
  np.testing.assert_allclose(stats.mean, everything.mean(0), rtol=1e-5)
  np.testing.assert_allclose(stats.std, everything.std(0), rtol=1e-4)
  assert float(stats.count) == 71
  x = jnp.asarray(everything[:2])
  np.testing.assert_allclose(networks_lib.normalize(stats, x),
                             (everything[:2] - everything.mean(0)) / everything.std(0), rtol=1e-4)


def test_gaussian_log_prob_and_entropy_by_hand():
  x, m, s = jnp.array([1.0, -2.0]), jnp.array([0.0, -1.0]), jnp.array([2.0, 0.5])
  by_hand = sum(-0.5 * ((xi - mi) / si) ** 2 - math.log(si) - 0.5 * math.log(2 * math.pi)
                for xi, mi, si in zip([1.0, -2.0], [0.0, -1.0], [2.0, 0.5]))
  assert float(networks_lib.gaussian_log_prob(x, m, jnp.log(s))) == pytest.approx(by_hand)
  # Entropy = E[-log p]: check against a Monte-Carlo estimate.
  eps = jax.random.normal(jax.random.PRNGKey(0), (200_000, 2))
  mc = -jnp.mean(networks_lib.gaussian_log_prob(m + s * eps, m, jnp.log(s)))
  assert float(networks_lib.gaussian_entropy(jnp.log(s))) == pytest.approx(float(mc), abs=0.01)


@pytest.mark.parametrize("policy", ["lstm", "mlp"])
@pytest.mark.slow
def test_export_roundtrip_gives_identical_actions(tmp_path, policy):
  cfg = networks_lib.NetworkConfig(policy=policy, lstm_sizes=(8, 8), policy_hidden_sizes=(16,),
                                   value_hidden_sizes=(8,))
  nets = networks_lib.make_networks(cfg, {"state": (5,), "privileged_state": (7,)}, 3,
                                    [5.0, 10.0, 2.0])
  params = networks_lib.init_params(nets, jax.random.PRNGKey(2))
  # Make the output layer non-trivial so actions are not ~0.
  params = jax.tree.map(lambda x: x * 3.0, params)
  obs_seq = 2.0 + 3.0 * jax.random.normal(jax.random.PRNGKey(3), (6, 5))
  stats = networks_lib.update_statistics(networks_lib.init_statistics(5), obs_seq)
  export_lib.export_policy(str(tmp_path), nets, params["policy"], stats)
  exported = export_lib.load_exported(str(tmp_path))
  # The same jitted computation on the training-side params.
  reference = jax.jit(lambda c, o: nets.actor.apply(params["policy"], c,
                                                    networks_lib.normalize(stats, o)))
  carry_a = networks_lib.init_carry(cfg)
  carry_b = exported.init_carry()
  for obs in obs_seq:
    carry_a, mean, _ = reference(carry_a, obs)
    carry_b, action = exported.policy_fn(carry_b, obs)
    np.testing.assert_array_equal(np.asarray(action), np.asarray(mean))
  assert float(jnp.max(jnp.abs(mean))) > 1e-2
  assert exported.config["action_size"] == 3


@pytest.mark.slow
def test_log_std_parameter_is_projected_into_its_range_and_can_come_back():
  cfg = networks_lib.NetworkConfig(lstm_sizes=(4, 4), policy_hidden_sizes=(8,),
                                   value_hidden_sizes=(8,), init_log_std=-3.5, max_log_std=-3.0)
  nets = networks_lib.make_networks(cfg, {"state": (3,), "privileged_state": (5,)}, 2, [2.0, 3.0])
  policy = networks_lib.init_params(nets, jax.random.PRNGKey(0))["policy"]
  inner = dict(policy["params"], log_std=jnp.array([-2.0, -9.0]))
  projected = networks_lib.project_params({**policy, "params": inner}, cfg)
  np.testing.assert_allclose(projected["params"]["log_std"], [-3.0, cfg.min_log_std])
  # At the bound the NLL of a small error still has a gradient pulling the std down.
  def nll(p):
    _, mean, log_std = nets.actor.apply(p, networks_lib.init_carry(cfg, (1,)), jnp.zeros((1, 3)))
    return -jnp.sum(networks_lib.gaussian_log_prob(mean, mean, log_std))
  g = jax.grad(nll)(projected)["params"]["log_std"]
  assert float(g[0]) > 0.0  # descending it lowers log_std
