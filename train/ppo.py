"""Recurrent PPO with the oracle-supervised loss (paper, "Supervised Loss", eqs. 8-9).

One update:
  1. Roll the LSTM actor through B envs for `unroll_length` = T steps (`lax.scan`, or T calls
     of one compiled step with `rollout_loop="host"`), storing each sequence's initial carry;
     the carry is zeroed exactly where an episode starts.
  2. GAE value targets and advantages from the critic as it was before the update (fixed for all
     epochs, as in rsl_rl), then `num_updates_per_batch` epochs (`lax.scan`), each shuffling the
     B sequences over envs (never across time) into `num_minibatches` minibatches (`lax.scan`),
     each a gradient step on L_total = w_rl L_rl + w_sup L_sup (eq. 9) with truncated BPTT over
     the T steps. With `supervision="phased"` the epochs come in two phases: PPO on w_rl L_rl,
     then the supervised loss w_sup L_sup, each with its own Adam state (`PPOConfig`).
  3. Merge the rollout's observations into the running normalizer.

With `make_ppo(..., devices=[...])` the same update runs data-parallel over several devices and
processes, computing the same numbers (`train.parallel`, docs/multi_gpu.md).

Methods (`METHODS`): `bor` residual with w_sup = 10 (the paper's), `or` direct torque with
w_sup = 10, `resrl` residual with w_sup = 0 (the env keeps its R_tau reward), `il` w_rl = 0.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Sequence

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from train import config as config_lib
from train import envs
from train import losses
from train import networks as networks_lib
from train import parallel
from train import wrappers


@dataclasses.dataclass(frozen=True)
class PPOConfig:
  """Every hyperparameter of a run; saved as JSON beside its checkpoints.

  Attributes:
    robot: env name for `train.envs.make`.
    method: "bor", "or", "resrl" or "il" (see `METHODS`).
    residual: actions are residual torques tau_r added to tau_b (False: full torque).
    w_rl: weight of the PPO loss in eq. 9.
    w_sup: weight of the supervised loss in eq. 9.
    num_envs: parallel envs B.
    num_timesteps: env steps to train for.
    episode_length: time limit in env steps.
    action_repeat: env steps per action.
    full_reset: reset finished envs with a fresh `reset` (new randomization) instead of the
      cached first state.
    unroll_length: T, rollout / BPTT sequence length.
    num_minibatches: minibatches per epoch; must divide num_envs.
    num_updates_per_batch: epochs over each rollout (with `supervision="phased"`, the epochs of
      the PPO phase).
    replay_unroll: unroll factor of the `lax.scan` that replays the LSTM actor over a
      minibatch's sequences (`losses.replay_policy`): the same arithmetic, in fewer loop
      iterations (each a device-side loop step on a GPU); `unroll_length` unrolls it fully.
    supervision: how eq. 9's two terms are optimized. "joint": every gradient step descends
      w_rl L_rl + w_sup L_sup. "phased": each update first runs `num_updates_per_batch` epochs
      of PPO on w_rl L_rl alone, then `sup_updates_per_batch` epochs of the supervised loss
      w_sup L_sup on the same rollout, each phase with its own Adam state (the split of
      Phasic Policy Gradient, Cobbe et al. 2021). PPO's ratio then measures only the PPO
      phase's own steps: in the joint loss the supervised fit moves the mean by about a std
      per update, so the ratio leaves the clip range for almost every sample and the surrogate
      stops acting (docs/results.md, "How much the RL term of eq. 9 acts").
    sup_updates_per_batch: epochs of the supervised phase (0: `num_updates_per_batch`); read
      only with `supervision="phased"`.
    learning_rate: Adam step size (the initial one with the adaptive schedule); with
      `supervision="phased"`, the PPO phase's.
    sup_learning_rate: the supervised phase's Adam step size (0: `learning_rate`); read only
      with `supervision="phased"`.
    sup_decay_steps: inverse-time decay of the supervised phase's step size, as in
      stochastic approximation: after t env steps it is `sup_learning_rate / (1 + t /
      sup_decay_steps)` (half at `sup_decay_steps`, a third at twice that); 0 keeps it fixed.
      The oracle's torque is not a function of the policy's noisy observations, so a fixed
      step keeps moving the mean by the noise of each rollout's fit; read only with
      `supervision="phased"`.
    learning_rate_schedule: "fixed", or "adaptive" (rsl_rl's): before every gradient step the
      step size is divided by 1.5 when the minibatch's KL to the behaviour policy exceeds
      2 x `desired_kl` and multiplied by 1.5 when it is under half of it, within
      [`min_learning_rate`, 1e-2]. With `supervision="phased"` it sets the PPO phase's step
      size; the supervised phase keeps `sup_learning_rate`.
    min_learning_rate: the adaptive schedule's floor (rsl_rl's 1e-5).
    desired_kl: the KL that the adaptive schedule aims at (k3 estimate, mean over the
      minibatch's steps).
    max_grad_norm: gradient-norm clip, applied to the actor's and the critic's gradients apart.
    policy_ema: Polyak averaging of the actor: after every update the average moves to
      `policy_ema * average + (1 - policy_ema) * params` (a horizon of about
      1 / (1 - policy_ema) updates), and evaluations, exports and `trainer.make_policy` act with
      the average; the rollouts and the losses keep the latest parameters. 0: off (the latest
      parameters act everywhere).
    entropy_cost: weight of the entropy bonus in L_rl.
    value_cost: weight of the value MSE in L_rl.
    discounting: gamma.
    gae_lambda: GAE lambda.
    clipping_epsilon: PPO ratio clip.
    normalize_advantage: standardize advantages per minibatch.
    normalize_observations: running mean/std normalization of both observations.
    reward_scaling: multiplies rewards in the RL loss (not the logged return).
    checkpoint_every: save a checkpoint every this many updates (and at the end).
    keep_checkpoints: how many of the newest checkpoints (and their `exports/<step>`) to keep;
      0 keeps all (e.g. to evaluate a whole learning curve afterwards).
    num_evals: Brax's convention: evaluations of the deterministic policy spread evenly over
      training, the first before any update and the last at the end (0: none, 1: at the end).
    eval_episodes: episodes per evaluation, run batched from fixed keys (the same episodes each
      time, so points of the curve are comparable).
    eval_length: env steps of an evaluation episode (0: `episode_length`); it succeeds when it
      does not terminate within them.
    rollout_loop: how a rollout's T env steps run. "scan": one program, a `lax.scan` over the
      T steps (with the policy's forward pass). "host": one compiled step of every env (and the
      policy) that the host calls T times, and a small program that stacks the T transitions
      into the [T, B, ...] rollout; the arithmetic is the scan's, and the update's program is
      the same. A loop in XLA costs compile time of its own: on one H200 at 8192 Kangaroo envs
      the host's step compiled in 45.1 s where the scan took 75.9 s, and the first update came
      66.5 s after the trainer's start cold instead of 98.8 s, at the same training throughput
      (docs/results.md, "The rollout stepped from the host"); on the CPU both compile alike.
      `train.params` takes "host" on an accelerator. With several devices the scan is used.
    env_autotune: XLA's GEMM autotuning for the programs that step the env (the rollout with
      its policy forward, the evaluator, and on one device the reset) on a GPU; the update keeps
      it either way.
      Their matrices are per env and small: on one H200 at 8192 Kangaroo envs the env step alone
      ran in 56.5 ms with autotuning and 57.1 ms without, and compiled in 51.0-54.8 s against
      45.3 s (`benchmarks/compile_profile.py`). Off (False) they compile at
      `xla_gpu_autotune_level=0`; in a whole training run on one H200 that reached the first
      update no sooner (97.6 s cold against 96.0 s) and trained 3% slower, hence the default.
    seed: PRNG seed.
    network: actor/critic sizes.
    env: the env's config (`train.envs.default_config(robot)`; e.g. `EnvConfig(beta=1.0)`),
      None for an env that takes none.
  """
  robot: str = "point_mass_oracle"
  method: str = "bor"
  residual: bool = True
  w_rl: float = 1.0
  w_sup: float = 10.0
  num_envs: int = 4096
  num_timesteps: int = 200_000_000
  episode_length: int = 1000
  action_repeat: int = 1
  full_reset: bool = False
  unroll_length: int = 32
  num_minibatches: int = 4
  num_updates_per_batch: int = 4
  replay_unroll: int = 1
  supervision: str = "joint"
  sup_updates_per_batch: int = 0
  learning_rate: float = 3e-4
  learning_rate_schedule: str = "fixed"
  sup_learning_rate: float = 0.0
  sup_decay_steps: int = 0
  min_learning_rate: float = 1e-5
  desired_kl: float = 0.01
  max_grad_norm: float = 1.0
  policy_ema: float = 0.0
  entropy_cost: float = 1e-3
  value_cost: float = 0.5
  discounting: float = 0.99
  gae_lambda: float = 0.95
  clipping_epsilon: float = 0.2
  normalize_advantage: bool = True
  normalize_observations: bool = True
  reward_scaling: float = 1.0
  checkpoint_every: int = 50
  keep_checkpoints: int = 3
  num_evals: int = 0
  eval_episodes: int = 128
  eval_length: int = 0
  rollout_loop: str = "scan"
  env_autotune: bool = True
  seed: int = 0
  network: networks_lib.NetworkConfig = networks_lib.NetworkConfig()
  env: Any = None

  def __post_init__(self):
    for name in ("num_envs", "num_timesteps", "episode_length", "action_repeat", "unroll_length",
                 "num_minibatches", "num_updates_per_batch", "replay_unroll",
                 "checkpoint_every",
                 "eval_episodes"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"PPOConfig.{name} must be an integer >= 1, got {value!r}")
    for name in ("num_evals", "eval_length", "keep_checkpoints", "sup_updates_per_batch",
                 "sup_decay_steps"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"PPOConfig.{name} must be an integer >= 0, got {value!r}")
    if self.supervision not in SUPERVISION:
      raise ValueError(f"PPOConfig.supervision must be one of {SUPERVISION}, got "
                       f"{self.supervision!r}")
    if self.rollout_loop not in ROLLOUT_LOOPS:
      raise ValueError(f"PPOConfig.rollout_loop must be one of {ROLLOUT_LOOPS}, got "
                       f"{self.rollout_loop!r}")
    if self.learning_rate_schedule not in LR_SCHEDULES:
      raise ValueError(f"PPOConfig.learning_rate_schedule must be one of {LR_SCHEDULES}, got "
                       f"{self.learning_rate_schedule!r}")
    for name in ("learning_rate", "max_grad_norm", "reward_scaling", "clipping_epsilon",
                 "desired_kl", "min_learning_rate"):
      if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
        raise ValueError(f"PPOConfig.{name} must be a finite number > 0, got "
                         f"{getattr(self, name)!r}")
    for name in ("w_rl", "w_sup", "entropy_cost", "value_cost", "sup_learning_rate"):
      if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
        raise ValueError(f"PPOConfig.{name} must be a finite number >= 0, got "
                         f"{getattr(self, name)!r}")
    if not 0 <= self.policy_ema < 1:
      raise ValueError(f"PPOConfig.policy_ema must lie in [0, 1), got {self.policy_ema!r}")
    for name in ("discounting", "gae_lambda"):
      if not 0 <= getattr(self, name) <= 1:
        raise ValueError(f"PPOConfig.{name} must lie in [0, 1], got {getattr(self, name)!r}")

  def validate(self):
    """Checks between fields, once all of them are set (`train.config.override` calls it)."""
    if self.w_rl == 0 and self.w_sup == 0:
      raise ValueError("w_rl and w_sup are both 0: nothing to train")
    if self.num_envs % self.num_minibatches:
      raise ValueError(f"num_minibatches={self.num_minibatches} must divide "
                       f"num_envs={self.num_envs}")

  @property
  def steps_per_update(self) -> int:
    return self.num_envs * self.unroll_length * self.action_repeat

  @property
  def phases(self):
    """The update's phases as ((loss phase, epochs), ...): one joint phase, or with
    `supervision="phased"` a PPO phase and then a supervised one (a phase whose weight is 0 is
    left out)."""
    if self.supervision == "joint":
      return (("joint", self.num_updates_per_batch),)
    sup_epochs = self.sup_updates_per_batch or self.num_updates_per_batch
    return tuple((name, n) for name, n, w in (("rl", self.num_updates_per_batch, self.w_rl),
                                              ("sup", sup_epochs, self.w_sup)) if w > 0)


LR_SCHEDULES = ("fixed", "adaptive")
SUPERVISION = ("joint", "phased")
ROLLOUT_LOOPS = ("scan", "host")
# The argument of `HostRollout.act` that the trainer's compiled step takes as donated: the env
# state (333 MiB in 303 arrays at 8192 Kangaroo envs).
ACT_DONATE = (3,)
# The adaptive schedule's bounds and factor (rsl_rl's).
LR_MIN, LR_MAX, LR_FACTOR = 1e-5, 1e-2, 1.5  # LR_MIN: `PPOConfig.min_learning_rate`'s default

METHODS: Dict[str, Dict[str, Any]] = {
    "bor": dict(residual=True, w_rl=1.0, w_sup=10.0),
    "or": dict(residual=False, w_rl=1.0, w_sup=10.0),
    "resrl": dict(residual=True, w_rl=1.0, w_sup=0.0),
    "il": dict(residual=True, w_rl=0.0, w_sup=10.0),
}


def config_to_dict(cfg: PPOConfig) -> Dict[str, Any]:
  """JSON-ready dict of a config."""
  return config_lib.to_dict(cfg)


def config_from_dict(d: Mapping[str, Any]) -> PPOConfig:
  """Inverse of `config_to_dict` (its env config is the robot's, with the saved fields set).

  Raises:
    config.ConfigError: an unknown key or a bad value.
  """
  d = dict(d)
  robot = d.get("robot", PPOConfig.robot)
  try:
    env = envs.default_config(robot)
  except KeyError as e:
    raise config_lib.ConfigError(e.args[0]) from None
  return config_lib.from_dict(PPOConfig(robot=robot, env=env), d)


def make_config(method: str = "bor", robot: str = PPOConfig.robot,
                **overrides: Any) -> PPOConfig:
  """The preset of `method` (see `METHODS`) for env `robot` (its default env config), with
  `overrides` (dotted keys: "network.lstm_sizes", "env.beta") on top.

  Raises:
    config.ConfigError: an unknown method, key or a bad value.
  """
  if method not in METHODS:
    raise config_lib.ConfigError(f"unknown method {method!r}; expected one of {sorted(METHODS)}")
  try:
    env = envs.default_config(robot)
  except KeyError as e:
    raise config_lib.ConfigError(e.args[0]) from None
  cfg = dataclasses.replace(PPOConfig(robot=robot, env=env), method=method, **METHODS[method])
  return config_lib.override(cfg, overrides)


# ---------------------------------------------------------------------------------------------
# Training state.


@struct.dataclass
class TrainingState:
  """Everything a checkpoint holds.

  Attributes:
    params: {"policy": actor params, "value": critic params}.
    opt_state: optax state.
    normalizer: {"state": RunningStatistics, "privileged_state": RunningStatistics}.
    env_steps: () env steps so far.
    update_steps: () updates so far.
    rng: (2,) PRNG key (raw uint32, so it checkpoints as an array).
    policy_average: the actor's Polyak average (`PPOConfig.policy_ema`); None when off.
  """
  params: Dict[str, Any]
  opt_state: Any
  normalizer: Dict[str, networks_lib.RunningStatistics]
  env_steps: jax.Array
  update_steps: jax.Array
  rng: jax.Array
  policy_average: Any = None

  @property
  def acting_policy(self) -> Any:
    """The actor parameters that evaluations and exports act with: the Polyak average where
    `PPOConfig.policy_ema` keeps one, else the latest."""
    return self.params["policy"] if self.policy_average is None else self.policy_average


class RolloutState(NamedTuple):
  """What carries over between rollouts but is not checkpointed.

  Attributes:
    env_state: batched env `State`, [B] leaves.
    carry: actor carry, [B, ...] leaves (not yet reset for envs that just finished).
    episode_start: [B] 1.0 where `env_state.obs` is the first observation of an episode.
  """
  env_state: wrappers.State
  carry: Any
  episode_start: jax.Array


class PPO(NamedTuple):
  """The pure functions of one training setup.

  Attributes:
    networks: the actor/critic.
    env: the wrapped, batched training env.
    optimizer: the optax transform.
    init: `(key) -> TrainingState`.
    reset: `(key) -> RolloutState`.
    unroll: `(policy_params, normalizer, RolloutState, key) -> (Rollout, RolloutState, stats)`.
    rollout_step: jitted `(TrainingState, RolloutState) -> (Rollout, RolloutState, stats)`, the
      experience of one update (env steps and policy forward passes).
    update_step: jitted `(TrainingState, Rollout, stats) -> (TrainingState, metrics)`, the
      learning half of one update (GAE, every epoch of SGD, the normalizer).
    mesh: the 1-D device mesh (axis `parallel.ENV_AXIS`) of data-parallel training; None on one device.
      With a mesh, `init` returns a replicated state, `reset` an env-sharded `RolloutState`, and
      `unroll` is the per-device function (call it inside `shard_map`).
    place: `(TrainingState) -> TrainingState` on the devices `rollout_step` expects (e.g. a
      restored checkpoint; replicated over the mesh); identity on one device.
    host_rollout: with `PPOConfig.rollout_loop="host"`, the `HostRollout` whose programs
      `rollout_step` calls (the trainer compiles them ahead of time); None with the scan.
  """
  networks: networks_lib.PPONetworks
  env: Any
  optimizer: optax.GradientTransformation
  init: Callable
  reset: Callable
  unroll: Callable
  rollout_step: Callable
  update_step: Callable
  mesh: Optional[jax.sharding.Mesh] = None
  place: Callable = lambda ts: ts
  host_rollout: Optional["HostRollout"] = None

  def training_step(self, ts: "TrainingState", rs: "RolloutState"):
    """One whole update: `(TrainingState, RolloutState) -> (TrainingState, RolloutState,
    metrics)`."""
    rollout, rs, stats = self.rollout_step(ts, rs)
    ts, metrics = self.update_step(ts, rollout, stats)
    return ts, rs, metrics


# Env metrics whose mean over each update's rollout is logged as `rollout/<name>` (the DCM
# tracking error ‖e_ξ‖ in m, for the learning curve between evaluations).
ROLLOUT_MEANS = ("dcm_error",)


def sup_target(info: Mapping[str, jax.Array], residual: bool) -> jax.Array:
  """The supervised target of eq. 8: tau* - tau_b (residual) or tau* (direct). (..., nu)."""
  if residual:
    return info["oracle_torque"] - info["base_torque"]
  return info["oracle_torque"]


def shuffle_minibatches(rollout: losses.Rollout, key: jax.Array,
                        num_minibatches: int) -> losses.Rollout:
  """Permutes the B envs and splits them into M minibatches of whole sequences.

  Shuffles over envs, never across time: transitions [T, B, ...] -> [M, T, B / M, ...]; an env's
  initial carry and bootstrap observation ([B, ...] -> [M, B / M, ...]) move with it.
  """
  num_envs = rollout.transitions.reward.shape[1]
  perm = jax.random.permutation(key, num_envs)

  return losses.take_minibatches(rollout, perm, num_minibatches)


def adapt_learning_rate(opt_state, kl: jax.Array, desired_kl: float,
                        min_learning_rate: float = LR_MIN):
  """rsl_rl's adaptive step size on the `inject_hyperparams(adam)` state (the chain's second
  element): ÷1.5 above 2 x `desired_kl`, x1.5 below half of it, within
  [min_learning_rate, LR_MAX]."""
  inner = opt_state[1]
  lr = inner.hyperparams["learning_rate"]
  lr = jnp.where(kl > 2.0 * desired_kl, lr / LR_FACTOR,
                 jnp.where(kl < 0.5 * desired_kl, lr * LR_FACTOR, lr))
  lr = jnp.clip(lr, min_learning_rate, LR_MAX)
  inner = inner._replace(hyperparams={**inner.hyperparams, "learning_rate": lr})
  return (opt_state[0], inner) + tuple(opt_state[2:])


def make_ppo(env, cfg: PPOConfig, devices: Optional[Sequence[Any]] = None) -> PPO:
  """Builds the networks, the batched env and the jitted update for `env` (a single env).

  Args:
    env: a single env following the `train.envs` contract.
    cfg: the run's config; `cfg.num_envs` is the global batch B.
    devices: more than one device (e.g. `train.parallel.resolve_devices("all")`) trains
      data-parallel over them; None or one device is the single-device path.

  Raises:
    ValueError: num_minibatches (times the device count) does not divide num_envs.
  """
  if cfg.num_envs % cfg.num_minibatches:
    raise ValueError(f"num_minibatches={cfg.num_minibatches} must divide "
                     f"num_envs={cfg.num_envs}")
  devices = list(devices) if devices is not None else []
  num_shards = max(len(devices), 1)
  if cfg.num_envs % num_shards:
    raise ValueError(f"num_envs={cfg.num_envs} must be divisible by the device count "
                     f"{num_shards} (each device steps num_envs / {num_shards} envs)")
  if num_shards > 1 and (cfg.num_envs // num_shards) % cfg.num_minibatches:
    raise ValueError(f"num_envs={cfg.num_envs} must be divisible by num_minibatches x devices = "
                     f"{cfg.num_minibatches} x {num_shards} (each device takes an equal part of "
                     f"every minibatch)")
  if (most := getattr(env, "max_batch", None)) is not None:
    if num_shards > 1:
      raise ValueError("an env whose physics runs on MuJoCo Warp (EnvConfig.impl='warp') trains "
                       "on one device")
    if cfg.num_envs > most:
      raise ValueError(f"num_envs={cfg.num_envs} exceeds the env's batch limit {most} "
                       f"(EnvConfig.warp_max_envs: Warp pools the contacts of that many envs)")
  nets = networks_lib.make_networks(cfg.network, env.observation_size, env.action_size,
                                    env.action_scale)
  train_env = wrappers.wrap_for_training(env, cfg.episode_length, cfg.action_repeat,
                                         cfg.full_reset)
  # The actor and the critic are clipped separately: a large supervised (or value) gradient
  # must not shrink the other network's step through a shared global norm.
  clip = optax.clip_by_global_norm(cfg.max_grad_norm)
  adaptive = cfg.learning_rate_schedule == "adaptive"

  def make_optimizer(learning_rate, adaptive):
    adam = (optax.inject_hyperparams(optax.adam)(learning_rate=learning_rate) if adaptive
            else optax.adam(learning_rate))
    return optax.chain(optax.multi_transform({"policy": clip, "value": clip},
                                             {"policy": "policy", "value": "value"}), adam)

  optimizer = make_optimizer(cfg.learning_rate, adaptive)
  # Each phase's optimizer: the supervised phase of `supervision="phased"` at its own fixed step.
  optimizers = {"joint": optimizer, "rl": optimizer,
                "sup": make_optimizer(cfg.sup_learning_rate or cfg.learning_rate, False)}
  obs_keys = ("state", "privileged_state")
  phases = cfg.phases

  def init_opt_state(params):
    """One Adam state; with `supervision="phased"`, one per phase ({"rl": ..., "sup": ...})."""
    if cfg.supervision == "joint":
      return optimizer.init(params)
    return {name: optimizers[name].init(params) for name, _ in phases}

  def init(key: jax.Array) -> TrainingState:
    key, k_params = jax.random.split(key)
    params = networks_lib.init_params(nets, k_params)
    normalizer = {k: networks_lib.init_statistics(nets.observation_size[k][-1])
                  for k in obs_keys}
    return TrainingState(params=params, opt_state=init_opt_state(params),
                         normalizer=normalizer, env_steps=jnp.zeros((), jnp.int64
                         if jax.config.jax_enable_x64 else jnp.int32),
                         update_steps=jnp.zeros((), jnp.int32), rng=key,
                         policy_average=params["policy"] if cfg.policy_ema else None)

  def reset(key: jax.Array) -> RolloutState:
    env_state = train_env.reset(jax.random.split(key, cfg.num_envs))
    return RolloutState(env_state, networks_lib.init_carry(cfg.network, (cfg.num_envs,)),
                        jnp.ones((cfg.num_envs,)))

  def act(policy_params, normalizer, carry, key_t, axis_name=None):
    """One env step of the B envs with the policy's sampled action: `carry` = (env state,
    policy carry, episode start) before it and after it, with its transition and stats ([B])."""
    env_state, policy_carry, start = carry
    policy_carry = networks_lib.reset_carry(policy_carry, start, cfg.network)
    obs = networks_lib.normalize(normalizer["state"], env_state.obs["state"],
                                 cfg.network.obs_clip)
    policy_carry, mean, log_std = nets.actor.apply(policy_params, policy_carry, obs)
    action = mean + jnp.exp(log_std) * parallel.action_noise(key_t, mean.shape, axis_name)
    next_state = train_env.step(env_state, action)
    truncation = next_state.info["truncation"]
    transition = losses.Transition(
        obs=env_state.obs, action=action, reward=next_state.reward,
        termination=next_state.done * (1.0 - truncation), truncation=truncation,
        episode_start=start,
        behavior_log_prob=networks_lib.gaussian_log_prob(action, mean, log_std),
        sup_target=sup_target(env_state.info, cfg.residual))
    ep = next_state.info["episode_metrics"]
    success = next_state.metrics["success"] if "success" in next_state.metrics else truncation
    stats = {"done": next_state.done, "return": ep["return"] * next_state.done,
             "length": ep["length"] * next_state.done, "success": success * next_state.done}
    stats.update({k: next_state.metrics[k] for k in ROLLOUT_MEANS if k in next_state.metrics})
    return (next_state, policy_carry, next_state.done), (transition, stats)

  def unroll(policy_params, normalizer, rollout_state: RolloutState, key: jax.Array,
             axis_name: Optional[str] = None):
    """T env steps of the B envs; returns ([T, B] rollout, new state, episode stats).

    With `axis_name` (inside `shard_map`), B is this device's envs and the action noise is its
    rows of the whole batch's noise; the stats are this device's sums.
    """
    env_state, carry, start = rollout_state
    # Stored carry = the one step 0 consumes, so replay starts exactly where the rollout did.
    initial_carry = networks_lib.reset_carry(carry, start, cfg.network)
    step = lambda c, k: act(policy_params, normalizer, c, k, axis_name)
    (env_state, carry, start), (transitions, stats) = jax.lax.scan(
        step, (env_state, initial_carry, start), jax.random.split(key, cfg.unroll_length))
    rollout = losses.Rollout(transitions, initial_carry, env_state.obs)
    stats = jax.tree.map(jnp.sum, stats)
    return rollout, RolloutState(env_state, carry, start), stats

  def host_act(policy_params, normalizer, rng, env_state, carry, start, t):
    """Step `t` of `unroll` from a `RolloutState`'s three parts (its key from the update's
    `rng`, as `make_steps` splits it): (new state, its transition, its stats summed over the
    envs)."""
    _, k_unroll, _ = jax.random.split(rng, 3)
    key_t = jax.random.split(k_unroll, cfg.unroll_length)[t]
    carry, (transition, stats) = act(policy_params, normalizer, (env_state, carry, start), key_t)
    return RolloutState(*carry), transition, jax.tree.map(jnp.sum, stats)

  def host_finish(carry, start, transitions, stats):
    """The T steps of `host_act` as `unroll`'s rollout parts: ([T, B] transitions, the
    initial carry, the stats summed over the steps)."""
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *transitions)
    total = jax.tree.map(lambda *x: functools.reduce(jnp.add, x), *stats)
    return stacked, networks_lib.reset_carry(carry, start, cfg.network), total

  grad_fn = jax.value_and_grad(losses.compute_loss, has_aux=True)

  def sgd_step(carry, minibatch: losses.Rollout, phase: str = "joint", scale=None):
    params, opt_state, normalizer = carry
    (_, metrics), grads = grad_fn(params, normalizer, minibatch, nets, cfg, phase)
    if adaptive and phase != "sup":  # the step size for this step, from the KL it reaches
      opt_state = adapt_learning_rate(opt_state, metrics["policy/kl"], cfg.desired_kl,
                                      cfg.min_learning_rate)
      metrics["optimizer/learning_rate"] = opt_state[1].hyperparams["learning_rate"]
    updates, opt_state = optimizers[phase].update(grads, opt_state, params)
    if scale is not None:  # Adam's step is linear in its step size: this scales the step size
      updates = jax.tree.map(lambda u: u * scale, updates)
    params = optax.apply_updates(params, updates)
    params = {**params, "policy": networks_lib.project_params(params["policy"], cfg.network)}
    metrics["grad_norm"] = optax.tree.norm(grads)
    return (params, opt_state, normalizer), metrics

  def run_phases(params, opt_state, normalizer, whole, minibatch_fn, key, env_steps):
    """Every phase's epochs over the rollout `whole`: (params, opt_state, metrics).

    `env_steps` (the training's steps before this update) sets the supervised phase's step
    size under `sup_decay_steps`.

    The metrics are each phase's means over its steps, plus `policy/kl_last_epoch` (the KL of
    its last epoch) and `policy/sup_error_first_epoch`; a later phase's metrics that an earlier
    phase also logs are named `<phase>/<name>` (the supervised phase's `sup/kl`, ...).
    """
    per_phase = cfg.supervision != "joint"  # opt_state is then {phase: state}
    metrics = {}
    for i, (phase, epochs) in enumerate(phases):
      state = opt_state[phase] if per_phase else opt_state
      scale = None
      if phase == "sup" and cfg.sup_decay_steps:
        scale = 1.0 / (1.0 + env_steps.astype(jnp.float32) / cfg.sup_decay_steps)
      step = functools.partial(sgd_step, phase=phase, scale=scale)
      (params, state, _), m = jax.lax.scan(
          lambda c, k: jax.lax.scan(step, c, minibatch_fn(whole, k)),
          (params, state, normalizer),
          jax.random.split(jax.random.fold_in(key, i) if i else key, epochs))
      opt_state = {**opt_state, phase: state} if per_phase else state
      if scale is not None:
        m["optimizer/sup_learning_rate"] = (cfg.sup_learning_rate or cfg.learning_rate) * scale
      # The KL where the phase ends, and the supervised error on its first epoch, where each
      # minibatch is new to this update's steps (the policy's error on fresh experience).
      firsts = {"policy/kl_last_epoch": jnp.mean(m["policy/kl"][-1]),
                "policy/sup_error_first_epoch": jnp.mean(m["policy/sup_error"][0])}
      m = {**jax.tree.map(jnp.mean, m), **firsts}
      for k, v in m.items():
        metrics[k if k not in metrics else f"{phase}/{k.split('/', 1)[-1]}"] = v
    return params, opt_state, metrics

  def make_steps(unroll_fn, gather_fn, minibatch_fn):
    """The two halves of one update from their device-dependent parts: `unroll_fn` as `unroll`,
    `gather_fn(rollout) -> rollout` (the whole batch for the normalizer and the minibatches),
    `minibatch_fn(rollout, key) -> [M, ...] minibatches`.

    Returns (rollout_step, update_step): `rollout_step(ts, rs) -> (rollout, rs, stats)` collects
    the experience of the update and `update_step(ts, rollout, stats) -> (ts, metrics)` learns
    from it; both split `ts.rng` the same way, so the pair computes one fused update."""
    def rollout_step(ts: TrainingState, rs: RolloutState):
      _, k_unroll, _ = jax.random.split(ts.rng, 3)
      return unroll_fn(ts.params["policy"], ts.normalizer, rs, k_unroll)

    def update_step(ts: TrainingState, rollout: losses.Rollout, stats):
      rng, _, k_sgd = jax.random.split(ts.rng, 3)
      whole = gather_fn(rollout)
      # Value targets and advantages once, from the critic before this update's epochs.
      whole = losses.with_targets(ts.params, ts.normalizer, whole, nets, cfg)
      # The loss normalizes with the statistics the rollout used, so the first epoch's ratio is
      # exactly 1; the new observations enter the statistics afterwards.
      params, opt_state, metrics = run_phases(ts.params, ts.opt_state, ts.normalizer, whole,
                                              minibatch_fn, k_sgd, ts.env_steps)
      normalizer = ts.normalizer
      if cfg.normalize_observations:
        normalizer = {k: networks_lib.update_statistics(normalizer[k], whole.transitions.obs[k])
                      for k in obs_keys}
      stats = dict(stats)
      for k in ROLLOUT_MEANS:  # sums over the whole batch's steps
        if k in stats:
          metrics[f"rollout/{k}"] = stats.pop(k) / cfg.steps_per_update
      metrics.update({f"episode/{k}": v for k, v in stats.items()})
      metrics["rollout/reward"] = jnp.mean(whole.transitions.reward)
      average = ts.policy_average
      if average is not None:
        average = jax.tree.map(lambda a, p: cfg.policy_ema * a + (1.0 - cfg.policy_ema) * p,
                               average, params["policy"])
      ts = TrainingState(params=params, opt_state=opt_state, normalizer=normalizer,
                         env_steps=ts.env_steps + cfg.steps_per_update,
                         update_steps=ts.update_steps + 1, rng=rng, policy_average=average)
      return ts, metrics
    return rollout_step, update_step

  if num_shards == 1:
    rollout_step, update_step = make_steps(
        unroll, lambda r: r, lambda r, k: shuffle_minibatches(r, k, cfg.num_minibatches))
    # `init` and `reset` are jitted (op-by-op they would compile hundreds of tiny programs, which
    # costs minutes on a GPU), and every state they or `place` give is committed to the device:
    # the first update then sees the same argument shardings as every later one and compiles once.
    device = jax.devices()[0]
    place = lambda tree: jax.device_put(tree, device)
    init_jit, reset_jit = jax.jit(init), jax.jit(reset)
    host_rollout = None
    if cfg.rollout_loop == "host":
      host_rollout = HostRollout(host_act, host_finish, cfg.unroll_length)
      rollout_step = host_rollout.compose(jax.jit(host_act), jax.jit(host_finish))
    else:
      rollout_step = jax.jit(rollout_step)
    return PPO(nets, train_env, optimizer, lambda key: place(init_jit(key)),
               lambda key: place(reset_jit(key)), unroll, rollout_step,
               jax.jit(update_step), place=place, host_rollout=host_rollout)
  if cfg.rollout_loop != "scan":  # the accelerator's default (`train.params`): logged, not warned
    logging.getLogger(__name__).info(
        "rollout_loop=%r runs on one device; training on %d devices scans the rollout",
        cfg.rollout_loop, num_shards)
  return parallel.data_parallel(PPO(nets, train_env, optimizer, init, reset, unroll, None, None),
                                cfg, devices, make_steps, RolloutState)


class HostRollout(NamedTuple):
  """A rollout that the host steps (`PPOConfig.rollout_loop="host"`): `act` is
  `(policy_params, normalizer, rng, env_state, carry, episode_start, t) -> (RolloutState,
  Transition, stats)`, one env step of every env, and `finish` is `(carry, episode_start,
  (Transition,) * T, (stats,) * T) -> ([T, B] Transition, initial carry, stats)`; both pure, to
  jit or compile. A compiled `act` may take its env state as donated (`ACT_DONATE`): a step
  leaves the env state's unchanged fields where they are, as the scan's loop does, instead of
  copying them into new buffers; a `rollout_step` composed from it then consumes the env state
  it is given."""
  act: Callable
  finish: Callable
  unroll_length: int

  def act_args(self, ts: TrainingState, rs: RolloutState, t) -> tuple:
    """`act`'s arguments for step `t` (an int32 scalar, or its shape) from `rs`."""
    return (ts.params["policy"], ts.normalizer, ts.rng, *rs, t)

  def finish_args(self, first: RolloutState, transitions, stats) -> tuple:
    """`finish`'s arguments for the T steps' `transitions` and `stats` from `first`."""
    return (first.carry, first.episode_start, tuple(transitions), tuple(stats))

  def donating_act(self) -> Callable:
    """`act` jitted with its env state donated (`ACT_DONATE`), as the trainer compiles it."""
    return jax.jit(self.act, donate_argnums=ACT_DONATE)

  def compose(self, act: Callable, finish: Callable) -> Callable:
    """`rollout_step` from the callables `act` and `finish` (jitted or compiled):
    `(TrainingState, RolloutState) -> (Rollout, RolloutState, stats)`, as the scan's."""
    steps = [np.int32(t) for t in range(self.unroll_length)]

    def rollout_step(ts: TrainingState, rs: RolloutState):
      first, transitions, stats = rs, [], []
      for t in steps:  # dispatched asynchronously: the host runs ahead of the device
        rs, transition, s = act(*self.act_args(ts, rs, t))
        transitions.append(transition)
        stats.append(s)
      stacked, initial_carry, total = finish(*self.finish_args(first, transitions, stats))
      return losses.Rollout(stacked, initial_carry, rs.env_state.obs), rs, total

    return rollout_step
