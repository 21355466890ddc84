"""Actor and critic networks, observation normalization, and the exported policy.

The paper's "Technical Implementation": the actor is a two-layer LSTM with 256 units per layer,
then a 512-unit hidden layer and a linear output; the critic is an MLP of 512-256-256 on the
privileged observation; every hidden layer uses ELU.

The actor is a Gaussian over torque in N·m (no tanh squashing):
  mean    = action_scale * Dense(h)                  (action_scale = torque limits, (nu,))
  log_std = log(action_scale) + learned log_std      (one (nu,) parameter, state independent)
so the network works in units of the torque limit and the loss in N·m. The output layer starts
near zero, so a residual policy starts as the Base policy.

This module depends on flax/jax/numpy only, so that `train.export.load_exported` rebuilds a
trained policy without the training code, for plain-MuJoCo replay.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, NamedTuple, Sequence, Tuple

from flax import linen as nn
from flax import struct
import jax
import jax.numpy as jnp
import numpy as np

Carry = Any  # tuple over LSTM layers of (c, h), each (..., size); () for the MLP actor.


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
  """Network hyperparameters.

  Attributes:
    policy: "lstm" (the paper's actor) or "mlp" (a feed-forward actor, for peer checks).
    lstm_sizes: units of each LSTM layer.
    policy_hidden_sizes: ELU layers after the LSTM (for "mlp": the whole actor trunk).
    value_hidden_sizes: ELU layers of the critic.
    init_log_std: initial log std in units of the torque limit.
    min_log_std, max_log_std: clip range of the learned log std (same units).
    obs_clip: normalized observations are clipped to [-obs_clip, obs_clip].
  """
  policy: str = "lstm"
  lstm_sizes: Tuple[int, ...] = (256, 256)
  policy_hidden_sizes: Tuple[int, ...] = (512,)
  value_hidden_sizes: Tuple[int, ...] = (512, 256, 256)
  init_log_std: float = -1.0
  min_log_std: float = -7.0
  max_log_std: float = 1.0
  obs_clip: float = 10.0

  def __post_init__(self):
    if self.policy not in ("lstm", "mlp"):
      raise ValueError(f"NetworkConfig.policy must be 'lstm' or 'mlp', got {self.policy!r}")
    for name in ("lstm_sizes", "policy_hidden_sizes", "value_hidden_sizes"):
      sizes = getattr(self, name)
      if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in sizes):
        raise ValueError(f"NetworkConfig.{name} must hold integers >= 1, got {sizes!r}")
    if self.policy == "lstm" and not self.lstm_sizes:
      raise ValueError("NetworkConfig.lstm_sizes must name at least one layer for an LSTM actor")
    for name in ("init_log_std", "min_log_std", "max_log_std"):
      if not math.isfinite(getattr(self, name)):
        raise ValueError(f"NetworkConfig.{name} must be finite, got {getattr(self, name)!r}")
    if not (math.isfinite(self.obs_clip) and self.obs_clip > 0):
      raise ValueError(f"NetworkConfig.obs_clip must be a finite number > 0, got "
                       f"{self.obs_clip!r}")


  def validate(self):
    """Checks between fields, once all of them are set (`train.config.override` calls it)."""
    if not self.min_log_std <= self.max_log_std:
      raise ValueError(f"network.min_log_std={self.min_log_std} exceeds "
                       f"network.max_log_std={self.max_log_std}")


def network_config_from_dict(d: Dict[str, Any]) -> NetworkConfig:
  """Builds a `NetworkConfig` from its `dataclasses.asdict` (lists become tuples)."""
  fields = {f.name for f in dataclasses.fields(NetworkConfig)}
  kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields}
  return NetworkConfig(**kw)


# ---------------------------------------------------------------------------------------------
# Running observation statistics (parallel Welford update, as Brax's `running_statistics`).


@struct.dataclass
class RunningStatistics:
  """Running mean / std of an observation vector.

  Attributes:
    count: () number of samples seen.
    mean: (n,) mean.
    summed_variance: (n,) sum of squared deviations.
    std: (n,) standard deviation, clipped to [1e-6, 1e6].
  """
  count: jax.Array
  mean: jax.Array
  summed_variance: jax.Array
  std: jax.Array


def init_statistics(size: int) -> RunningStatistics:
  """Statistics of nothing: mean 0, std 1. Shapes: (size,)."""
  return RunningStatistics(count=jnp.zeros(()), mean=jnp.zeros((size,)),
                           summed_variance=jnp.zeros((size,)), std=jnp.ones((size,)))


def update_statistics(stats: RunningStatistics, batch: jax.Array) -> RunningStatistics:
  """Merges a batch (..., n) into the statistics (Chan et al.'s parallel update)."""
  x = jnp.reshape(batch, (-1, batch.shape[-1])).astype(jnp.float32)
  n = x.shape[0]
  batch_mean = jnp.mean(x, axis=0)
  batch_m2 = jnp.sum(jnp.square(x - batch_mean), axis=0)
  count = stats.count + n
  delta = batch_mean - stats.mean
  mean = stats.mean + delta * n / count
  summed_variance = stats.summed_variance + batch_m2 + jnp.square(delta) * stats.count * n / count
  std = jnp.clip(jnp.sqrt(summed_variance / count), 1e-6, 1e6)
  return RunningStatistics(count=count, mean=mean, summed_variance=summed_variance, std=std)


def normalize(stats: RunningStatistics, x: jax.Array, clip: float = 10.0) -> jax.Array:
  """(x - mean) / std, clipped to [-clip, clip]. x: (..., n)."""
  return jnp.clip((x - stats.mean) / stats.std, -clip, clip)


# ---------------------------------------------------------------------------------------------
# Modules.


class MLP(nn.Module):
  """ELU MLP; `output_size` > 0 adds a final linear layer."""
  hidden_sizes: Sequence[int]
  output_size: int = 0
  output_scale: float = 1.0

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    for i, size in enumerate(self.hidden_sizes):
      x = nn.elu(nn.Dense(size, name=f"hidden_{i}")(x))
    if self.output_size:
      x = nn.Dense(self.output_size, name="output",
                   kernel_init=nn.initializers.variance_scaling(
                       self.output_scale, "fan_in", "truncated_normal"))(x)
    return x


class Actor(nn.Module):
  """Gaussian actor over torque, one step at a time.

  `__call__(carry, obs)` with obs (..., obs_size) (normalized) returns
  `(carry, mean (..., nu), log_std (..., nu))`, mean and std in N·m.
  """
  action_size: int
  action_scale: Tuple[float, ...]
  config: NetworkConfig = NetworkConfig()

  @nn.compact
  def __call__(self, carry: Carry, obs: jax.Array):
    cfg = self.config
    x = obs
    new_carry = []
    if cfg.policy == "lstm":
      for i, (size, c) in enumerate(zip(cfg.lstm_sizes, carry)):
        c, x = nn.OptimizedLSTMCell(size, name=f"lstm_{i}")(c, x)
        new_carry.append(c)
    elif cfg.policy != "mlp":
      raise ValueError(f"unknown policy {cfg.policy!r}; expected 'lstm' or 'mlp'")
    out = MLP(cfg.policy_hidden_sizes, self.action_size, output_scale=0.01, name="trunk")(x)
    log_std = self.param("log_std", nn.initializers.constant(cfg.init_log_std),
                         (self.action_size,))
    log_std = jnp.clip(log_std, cfg.min_log_std, cfg.max_log_std)
    scale = jnp.asarray(self.action_scale, jnp.float32)
    mean = scale * out
    log_std = jnp.broadcast_to(log_std + jnp.log(scale), mean.shape)
    return tuple(new_carry), mean, log_std


class Critic(nn.Module):
  """State-value MLP on the (normalized) privileged observation: (..., priv_size) -> (...)."""
  config: NetworkConfig = NetworkConfig()

  @nn.compact
  def __call__(self, obs: jax.Array) -> jax.Array:
    return MLP(self.config.value_hidden_sizes, 1, name="mlp")(obs)[..., 0]


def init_carry(config: NetworkConfig, batch_shape: Tuple[int, ...] = ()) -> Carry:
  """Zero recurrent state: per LSTM layer `(c, h)`, each batch_shape + (size,). `()` for MLP."""
  if config.policy != "lstm":
    return ()
  return tuple((jnp.zeros(batch_shape + (s,)), jnp.zeros(batch_shape + (s,)))
               for s in config.lstm_sizes)


def reset_carry(carry: Carry, reset: jax.Array, config: NetworkConfig) -> Carry:
  """Zeroes the carry of every env whose `reset` (B,) flag is set (an episode starts there)."""
  fresh = init_carry(config, reset.shape)
  def where(z, c):
    r = jnp.reshape(reset > 0, reset.shape + (1,) * (c.ndim - reset.ndim))
    return jnp.where(r, z, c)
  return jax.tree.map(where, fresh, carry)


class PPONetworks(NamedTuple):
  """The actor and critic modules and their configuration."""
  actor: Actor
  critic: Critic
  config: NetworkConfig
  observation_size: Dict[str, Tuple[int, ...]]
  action_size: int


def make_networks(config: NetworkConfig, observation_size: Dict[str, Any], action_size: int,
                  action_scale: Sequence[float]) -> PPONetworks:
  """Builds the actor (on obs["state"]) and the critic (on obs["privileged_state"])."""
  sizes = {k: tuple(np.atleast_1d(v).tolist()) for k, v in observation_size.items()}
  scale = tuple(float(a) for a in np.broadcast_to(np.asarray(action_scale, np.float64),
                                                  (action_size,)))
  return PPONetworks(actor=Actor(action_size, scale, config), critic=Critic(config),
                     config=config, observation_size=sizes, action_size=action_size)


def init_params(networks: PPONetworks, key: jax.Array) -> Dict[str, Any]:
  """Initial `{"policy": ..., "value": ...}` parameters."""
  k_pi, k_v = jax.random.split(key)
  obs = jnp.zeros(networks.observation_size["state"])
  priv = jnp.zeros(networks.observation_size["privileged_state"])
  policy = networks.actor.init(k_pi, init_carry(networks.config), obs)
  value = networks.critic.init(k_v, priv)
  return {"policy": policy, "value": value}


def project_params(policy_params: Dict[str, Any], config: NetworkConfig) -> Dict[str, Any]:
  """Clips the actor's log-std parameter into [min_log_std, max_log_std] after an update.

  The forward pass clips too, but a clipped parameter gets no gradient and would stay stuck at the
  bound; projecting the parameter itself keeps it inside, where the loss can move it back.
  """
  inner = dict(policy_params["params"])
  if "log_std" not in inner:
    return policy_params
  inner["log_std"] = jnp.clip(inner["log_std"], config.min_log_std, config.max_log_std)
  return {**policy_params, "params": inner}


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
  """log N(x; mean, exp(log_std)^2) summed over the last axis: (..., nu) -> (...)."""
  z = (x - mean) * jnp.exp(-log_std)
  return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
  """Entropy of a diagonal Gaussian, summed over the last axis: (..., nu) -> (...)."""
  return jnp.sum(log_std + 0.5 * math.log(2.0 * math.pi * math.e), axis=-1)
