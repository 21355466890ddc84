"""PPO and supervised losses (paper, "Supervised Loss", eqs. 8-9).

All functions are pure. Rollout arrays are time-major: [T, B] for T steps of B envs.

  L_rl    = L_clip + value_cost * L_value - entropy_cost * H
  L_sup   = -log pi_r(tau_target | s)                                    (eq. 8)
  L_total = w_rl * L_rl + w_sup * L_sup                                  (eq. 9)

with tau_target = tau* - tau_b for the residual methods and tau* for direct torque (`or`).
"""

from __future__ import annotations

from typing import Any, Dict, NamedTuple, Tuple

import jax
import jax.numpy as jnp

from train import networks as networks_lib


class Transition(NamedTuple):
  """One rollout step of B envs; a rollout stacks T of them: every field is [T, B, ...].

  Attributes:
    obs: {"state": [T, B, obs_size], "privileged_state": [T, B, priv_size]}, raw observations.
    action: [T, B, nu] the sampled action (residual or full torque, N·m).
    reward: [T, B] reward of the step.
    termination: [T, B] 1.0 where the step ended the episode early (not the time limit).
    truncation: [T, B] 1.0 where the step hit the time limit.
    episode_start: [T, B] 1.0 where obs is the first of an episode; the carry was reset there.
    behavior_log_prob: [T, B] log pi_old(action | history).
    sup_target: [T, B, nu] supervised target (tau* - tau_b, or tau* for direct torque).
    value_target: [T, B] GAE value targets v_s; None until `with_targets` fills it (and
      `advantage`) once per update from the critic before the epochs, as rsl_rl and most PPO
      codes do: fixed targets keep many epochs from chasing the critic's own moving bootstrap.
    advantage: [T, B] GAE advantages, or None (see `value_target`).
  """
  obs: Dict[str, jax.Array]
  action: jax.Array
  reward: jax.Array
  termination: jax.Array
  truncation: jax.Array
  episode_start: jax.Array
  behavior_log_prob: jax.Array
  sup_target: jax.Array
  value_target: Any = None
  advantage: Any = None


class Rollout(NamedTuple):
  """A batch of sequences for truncated BPTT.

  Attributes:
    transitions: `Transition` with [T, B, ...] fields.
    initial_carry: actor carry fed to step 0 of each sequence, [B, ...] leaves.
    bootstrap_obs: {"state": [B, ...], "privileged_state": [B, ...]} observation after step T-1.
  """
  transitions: Transition
  initial_carry: Any
  bootstrap_obs: Dict[str, jax.Array]


def compute_gae(truncation: jax.Array, termination: jax.Array, rewards: jax.Array,
                values: jax.Array, bootstrap_value: jax.Array, lambda_: float,
                discount: float) -> Tuple[jax.Array, jax.Array]:
  """Generalized advantage estimation, with Brax's handling of auto-reset.

  After an auto-reset values[t + 1] belongs to the next episode: a termination zeroes it, and a
  truncated step (whose true next value is unknown) is dropped from the targets.

  Args:
    truncation: [T, B] time-limit flags.
    termination: [T, B] early-termination flags.
    rewards: [T, B].
    values: [T, B] V(s_t).
    bootstrap_value: [B] V(s_T).
    lambda_: GAE lambda.
    discount: gamma.

  Returns:
    vs: [T, B] value targets, advantages + values.
    advantages: [T, B] one-step advantages against vs_{t+1}, zero on truncated steps.
  """
  truncation_mask = 1.0 - truncation
  values_t_plus_1 = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
  deltas = (rewards + discount * (1.0 - termination) * values_t_plus_1 - values) * truncation_mask

  def backward(acc, x):
    mask, delta, term = x
    acc = delta + discount * (1.0 - term) * mask * lambda_ * acc
    return acc, acc

  _, vs_minus_v = jax.lax.scan(backward, jnp.zeros_like(bootstrap_value),
                               (truncation_mask, deltas, termination), reverse=True)
  vs = vs_minus_v + values
  vs_t_plus_1 = jnp.concatenate([vs[1:], bootstrap_value[None]], axis=0)
  advantages = (rewards + discount * (1.0 - termination) * vs_t_plus_1 - values) * truncation_mask
  return vs, advantages


def clipped_surrogate_loss(log_prob: jax.Array, behavior_log_prob: jax.Array,
                           advantages: jax.Array, clipping_epsilon: float) -> jax.Array:
  """PPO's clipped surrogate, -E[min(rho A, clip(rho, 1 - eps, 1 + eps) A)]. Inputs [T, B]."""
  rho = jnp.exp(log_prob - behavior_log_prob)
  surrogate = jnp.minimum(rho * advantages,
                          jnp.clip(rho, 1.0 - clipping_epsilon, 1.0 + clipping_epsilon) * advantages)
  return -jnp.mean(surrogate)


def value_loss(values: jax.Array, targets: jax.Array) -> jax.Array:
  """Mean squared error E[(V(s) - vs)^2]. Inputs [T, B]."""
  return jnp.mean(jnp.square(values - targets))


def entropy(log_std: jax.Array) -> jax.Array:
  """Mean entropy of the diagonal Gaussian policy, log_std [T, B, nu] -> ()."""
  return jnp.mean(networks_lib.gaussian_entropy(log_std))


def supervised_loss(mean: jax.Array, log_std: jax.Array, target: jax.Array) -> jax.Array:
  """Eq. 8: L_sup = -E[log pi_r(target | s)], the policy's NLL of the oracle target.

  Args:
    mean: [T, B, nu] policy mean (N·m).
    log_std: [T, B, nu] policy log std (log N·m).
    target: [T, B, nu] tau* - tau_b (residual) or tau* (direct torque).

  Returns:
    () the mean negative log-likelihood.
  """
  return -jnp.mean(networks_lib.gaussian_log_prob(target, mean, log_std))


def total_loss(l_rl: jax.Array, l_sup: jax.Array, w_rl: float, w_sup: float) -> jax.Array:
  """Eq. 9: L_total = w_rl * L_rl + w_sup * L_sup."""
  return w_rl * l_rl + w_sup * l_sup


def replay_policy(networks: networks_lib.PPONetworks, policy_params: Any,
                  obs: jax.Array, episode_start: jax.Array, initial_carry: Any,
                  unroll: int = 1):
  """Runs the actor over stored sequences, resetting the carry at episode starts.

  Gradients flow through the carry within a sequence (truncated BPTT) and stop at its stored
  initial carry.

  Args:
    networks: the actor/critic.
    policy_params: actor parameters.
    obs: [T, B, obs_size] normalized actor observations.
    episode_start: [T, B] carry-reset flags.
    initial_carry: [B, ...] carry fed to step 0.
    unroll: the scan's unroll factor (`PPOConfig.replay_unroll`); the result does not depend
      on it.

  Returns:
    mean, log_std: [T, B, nu].
  """
  def step(carry, x):
    obs_t, start_t = x
    carry = networks_lib.reset_carry(carry, start_t, networks.config)
    carry, mean, log_std = networks.actor.apply(policy_params, carry, obs_t)
    return carry, (mean, log_std)

  carry0 = jax.lax.stop_gradient(initial_carry)
  _, (mean, log_std) = jax.lax.scan(step, carry0, (obs, episode_start),
                                    unroll=min(int(unroll), obs.shape[0]))
  return mean, log_std


def _values(value_params, normalizer, rollout: Rollout, networks):
  """V(s_t) [T, B] and the bootstrap V(s_T) [B] of a rollout under critic `value_params`."""
  clip = networks.config.obs_clip
  norm = lambda x: networks_lib.normalize(normalizer["privileged_state"], x, clip)
  return (networks.critic.apply(value_params, norm(rollout.transitions.obs["privileged_state"])),
          networks.critic.apply(value_params, norm(rollout.bootstrap_obs["privileged_state"])))


def _targets(rollout: Rollout, values, bootstrap_value, cfg):
  """GAE's (v_s, advantages) [T, B], gradient-stopped."""
  data = rollout.transitions
  vs, advantages = compute_gae(data.truncation, data.termination,
                               data.reward * cfg.reward_scaling, values, bootstrap_value,
                               cfg.gae_lambda, cfg.discounting)
  return jax.lax.stop_gradient(vs), jax.lax.stop_gradient(advantages)


def with_targets(params: Dict[str, Any], normalizer, rollout: Rollout, networks, cfg) -> Rollout:
  """The rollout with `value_target` and `advantage` computed once, from the critic in `params`."""
  vs, advantages = _targets(rollout, *_values(params["value"], normalizer, rollout, networks), cfg)
  return rollout._replace(transitions=rollout.transitions._replace(value_target=vs,
                                                                   advantage=advantages))


PHASES = ("joint", "rl", "sup")


def compute_loss(params: Dict[str, Any], normalizer: Dict[str, networks_lib.RunningStatistics],
                 rollout: Rollout, networks: networks_lib.PPONetworks, cfg,
                 phase: str = "joint") -> Tuple[jax.Array, Dict[str, Any]]:
  """The loss of one minibatch of sequences: L_total (eq. 9), or one of its two terms.

  Args:
    params: {"policy": ..., "value": ...}.
    normalizer: {"state": stats, "privileged_state": stats}.
    rollout: `Rollout` with [T, B_mb] transitions.
    networks: the actor/critic.
    cfg: a `PPOConfig` (reads w_rl, w_sup, clipping_epsilon, entropy_cost, value_cost,
      normalize_advantage, replay_unroll).
    phase: "joint": w_rl L_rl + w_sup L_sup (eq. 9); "rl": w_rl L_rl, PPO's clipped surrogate,
      value loss and entropy bonus; "sup": w_sup L_sup (eq. 8), the actor alone.

  Returns:
    (loss, metrics) with the separate terms in metrics. The policy's KL to the behaviour policy,
    its clip fraction, std and supervised error are logged in every phase.
  """
  if phase not in PHASES:
    raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
  data = rollout.transitions
  clip = networks.config.obs_clip
  obs = networks_lib.normalize(normalizer["state"], data.obs["state"], clip)

  mean, log_std = replay_policy(networks, params["policy"], obs, data.episode_start,
                                rollout.initial_carry, cfg.replay_unroll)
  log_prob = networks_lib.gaussian_log_prob(data.action, mean, log_std)
  rho = jnp.exp(log_prob - data.behavior_log_prob)
  metrics = {
      "policy/approx_kl": jnp.mean(data.behavior_log_prob - log_prob),
      # Schulman's k3 estimate of KL(behaviour || current): >= 0 and of low variance.
      "policy/kl": _k3_kl(jax.lax.stop_gradient(log_prob - data.behavior_log_prob)),
      "policy/clip_fraction": jnp.mean(jnp.abs(rho - 1.0) > cfg.clipping_epsilon),
      "policy/std": jnp.mean(jnp.exp(log_std)),
      "policy/sup_error": jnp.mean(jnp.abs(mean - data.sup_target)),
  }
  l_rl = l_sup = jnp.zeros(())
  if phase in ("joint", "rl"):
    if data.advantage is None:
      raise ValueError("compute_loss needs the value targets and advantages of `with_targets`")
    values = _values(params["value"], normalizer, rollout, networks)[0]
    vs, advantages = data.value_target, data.advantage  # fixed once per update
    if cfg.normalize_advantage:
      advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    l_clip = clipped_surrogate_loss(log_prob, data.behavior_log_prob, advantages,
                                    cfg.clipping_epsilon)
    l_value = value_loss(values, vs)
    h = entropy(log_std)
    l_rl = l_clip + cfg.value_cost * l_value - cfg.entropy_cost * h
    metrics.update({"loss/rl": l_rl, "loss/policy": l_clip, "loss/value": l_value,
                    "loss/entropy": h})
  if phase in ("joint", "sup"):
    l_sup = supervised_loss(mean, log_std, data.sup_target)
    metrics["loss/sup"] = l_sup
  loss = total_loss(l_rl, l_sup, cfg.w_rl if phase != "sup" else 0.0,
                    cfg.w_sup if phase != "rl" else 0.0)
  metrics["loss/total"] = loss
  return loss, metrics


def _k3_kl(log_ratio: jax.Array) -> jax.Array:
  """Mean (r − 1) − log r, r = pi / pi_behaviour: Schulman's k3 estimate of KL(behaviour || pi)
  (log r clipped to ±20, so that a far-moved policy gives a large finite value)."""
  log_ratio = jnp.clip(log_ratio, -20.0, 20.0)
  return jnp.mean(jnp.expm1(log_ratio) - log_ratio)


def take_minibatches(rollout: Rollout, env_index: jax.Array,
                      num_minibatches: int) -> Rollout:
  """Envs `env_index` (in that order) split into M minibatches along the env axis."""

  def split_envs(x, axis):
    x = jnp.take(x, env_index, axis=axis)
    x = jnp.reshape(x, x.shape[:axis] + (num_minibatches, -1) + x.shape[axis + 1:])
    return jnp.moveaxis(x, axis, 0)

  return Rollout(
      transitions=jax.tree.map(lambda x: split_envs(x, 1), rollout.transitions),
      initial_carry=jax.tree.map(lambda x: split_envs(x, 0), rollout.initial_carry),
      bootstrap_obs=jax.tree.map(lambda x: split_envs(x, 0), rollout.bootstrap_obs))
