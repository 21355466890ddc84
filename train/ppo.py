"""Recurrent PPO with the oracle-supervised loss (paper, "Supervised Loss", eqs. 8-9).

One update:
  1. Roll the LSTM actor through B envs for `unroll_length` = T steps (`lax.scan`), storing each
     sequence's initial carry; the carry is zeroed exactly where an episode starts.
  2. GAE value targets and advantages from the critic as it was before the update (fixed for all
     epochs, as in rsl_rl), then `num_updates_per_batch` epochs (`lax.scan`), each shuffling the
     B sequences over envs (never across time) into `num_minibatches` minibatches (`lax.scan`),
     each a gradient step on L_total = w_rl L_rl + w_sup L_sup (eq. 9) with truncated BPTT over
     the T steps.
  3. Merge the rollout's observations into the running normalizer.

Data-parallel training (`make_ppo(..., devices=[...])`, see docs/multi_gpu.md): the B envs are
split over a 1-D device mesh (axis `ENV_AXIS`), and one update computes the same numbers as on one
device with the same B, up to float summation order:
  - the rollout runs per device (`jax.shard_map`) on B / N envs; each device draws the (B, nu)
    action noise of the whole batch and keeps its rows, so every env gets the noise it would get
    on one device; episode sums are `psum`med;
  - the rollout is then all-gathered once per update; every device draws the same permutation
    and takes its B / (M N) envs of each of the M minibatches, so minibatch m is the same set of
    envs as on one device;
  - the loss is written on global, env-sharded arrays (XLA SPMD), so its means, the advantage
    normalization and the gradient are over the whole minibatch: the gradient all-reduce is
    inserted by the compiler; params and optimizer state are replicated;
  - the normalizer is updated from the gathered rollout: the single-device computation itself.

Methods (`METHODS`): `bor` residual with w_sup = 10 (the paper's), `or` direct torque with
w_sup = 10, `resrl` residual with w_sup = 0 (the env keeps its R_tau reward), `il` w_rl = 0.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Sequence, Union

from flax import struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from train import losses
from train import networks as networks_lib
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
    num_updates_per_batch: epochs over each rollout.
    learning_rate: Adam step size.
    max_grad_norm: gradient-norm clip, applied to the actor's and the critic's gradients apart.
    entropy_cost: weight of the entropy bonus in L_rl.
    value_cost: weight of the value MSE in L_rl.
    discounting: gamma.
    gae_lambda: GAE lambda.
    clipping_epsilon: PPO ratio clip.
    normalize_advantage: standardize advantages per minibatch.
    normalize_observations: running mean/std normalization of both observations.
    reward_scaling: multiplies rewards in the RL loss (not the logged return).
    checkpoint_every: save a checkpoint every this many updates (and at the end).
    num_evals: Brax's convention: evaluations of the deterministic policy spread evenly over
      training, the first before any update and the last at the end (0: none, 1: at the end).
    eval_episodes: episodes per evaluation, run batched from fixed keys (the same episodes each
      time, so points of the curve are comparable).
    eval_length: env steps of an evaluation episode (0: `episode_length`); it succeeds when it
      does not terminate within them.
    seed: PRNG seed.
    network: actor/critic sizes.
    env_kwargs: extra env constructor arguments (e.g. {"beta": 1.0}).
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
  learning_rate: float = 3e-4
  max_grad_norm: float = 1.0
  entropy_cost: float = 1e-3
  value_cost: float = 0.5
  discounting: float = 0.99
  gae_lambda: float = 0.95
  clipping_epsilon: float = 0.2
  normalize_advantage: bool = True
  normalize_observations: bool = True
  reward_scaling: float = 1.0
  checkpoint_every: int = 50
  num_evals: int = 0
  eval_episodes: int = 128
  eval_length: int = 0
  seed: int = 0
  network: networks_lib.NetworkConfig = networks_lib.NetworkConfig()
  env_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)

  @property
  def steps_per_update(self) -> int:
    return self.num_envs * self.unroll_length * self.action_repeat


METHODS: Dict[str, Dict[str, Any]] = {
    "bor": dict(residual=True, w_rl=1.0, w_sup=10.0),
    "or": dict(residual=False, w_rl=1.0, w_sup=10.0),
    "resrl": dict(residual=True, w_rl=1.0, w_sup=0.0),
    "il": dict(residual=True, w_rl=0.0, w_sup=10.0),
}


def config_to_dict(cfg: PPOConfig) -> Dict[str, Any]:
  """JSON-ready dict of a config."""
  d = dataclasses.asdict(cfg)
  d["env_kwargs"] = dict(cfg.env_kwargs)
  return json.loads(json.dumps(d))


def config_from_dict(d: Mapping[str, Any]) -> PPOConfig:
  """Inverse of `config_to_dict`; unknown keys raise."""
  d = dict(d)
  net = networks_lib.network_config_from_dict(d.pop("network", {}))
  return with_overrides(PPOConfig(network=net), d)


def _coerce(value: Any, like: Any, key: str) -> Any:
  """Converts a CLI string (or JSON value) to the type of the field's current value."""
  if isinstance(value, str) and not isinstance(like, str):
    text = value.strip()
    if isinstance(like, bool):
      if text.lower() not in ("true", "false", "1", "0"):
        raise ValueError(f"{key}: expected a bool, got {value!r}")
      return text.lower() in ("true", "1")
    if isinstance(like, tuple):
      text = text.strip("()[] ")
      return tuple(int(x) if x.strip().lstrip("-").isdigit() else float(x)
                   for x in text.split(",") if x.strip())
    value = json.loads(text)
  if isinstance(like, bool):
    return bool(value)
  if isinstance(like, int):
    if float(value) != int(float(value)):
      raise ValueError(f"{key}: expected an int, got {value!r}")
    return int(float(value))
  if isinstance(like, float):
    return float(value)
  if isinstance(like, tuple):
    return tuple(value)
  if isinstance(like, Mapping):
    return dict(value)
  return value


def with_overrides(cfg: PPOConfig, overrides: Mapping[str, Any]) -> PPOConfig:
  """Returns cfg with `overrides` applied; keys may be dotted ("network.lstm_sizes",
  "env_kwargs.beta"); string values are parsed to the field's type (as from `--set k=v`)."""
  top: Dict[str, Any] = {}
  net: Dict[str, Any] = {}
  env_kwargs = dict(cfg.env_kwargs)
  names = {f.name for f in dataclasses.fields(PPOConfig)}
  net_names = {f.name for f in dataclasses.fields(networks_lib.NetworkConfig)}
  for key, value in overrides.items():
    head, _, rest = key.partition(".")
    if head == "network" and rest:
      if rest not in net_names:
        raise KeyError(f"unknown network field {rest!r}; known: {sorted(net_names)}")
      net[rest] = _coerce(value, getattr(cfg.network, rest), key)
    elif head == "network" and isinstance(value, Mapping):
      for k, v in value.items():
        net[k] = _coerce(v, getattr(cfg.network, k), f"network.{k}")
    elif head == "env_kwargs" and rest:
      env_kwargs[rest] = json.loads(value) if _is_json(value) else value
    elif key in names:
      top[key] = _coerce(value, getattr(cfg, key), key)
    else:
      raise KeyError(f"unknown config field {key!r}; known: {sorted(names)}")
  if "env_kwargs" in top:
    env_kwargs = dict(top.pop("env_kwargs"))
  return dataclasses.replace(cfg, network=dataclasses.replace(cfg.network, **net),
                             env_kwargs=env_kwargs, **top)


def _is_json(value: Any) -> bool:
  if not isinstance(value, str):
    return False
  try:
    json.loads(value)
    return True
  except ValueError:
    return False


def make_config(method: str = "bor", **overrides: Any) -> PPOConfig:
  """The preset of `method` (see `METHODS`) with `overrides` (dotted keys allowed) on top."""
  if method not in METHODS:
    raise KeyError(f"unknown method {method!r}; expected one of {sorted(METHODS)}")
  cfg = with_overrides(PPOConfig(), {"method": method, **METHODS[method]})
  return with_overrides(cfg, overrides)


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
  """
  params: Dict[str, Any]
  opt_state: Any
  normalizer: Dict[str, networks_lib.RunningStatistics]
  env_steps: jax.Array
  update_steps: jax.Array
  rng: jax.Array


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
    training_step: jitted `(TrainingState, RolloutState) -> (TrainingState, RolloutState, metrics)`.
    mesh: the 1-D device mesh (axis `ENV_AXIS`) of data-parallel training; None on one device.
      With a mesh, `init` returns a replicated state, `reset` an env-sharded `RolloutState`, and
      `unroll` is the per-device function (call it inside `shard_map`).
    place: `(TrainingState) -> TrainingState` on the devices `training_step` expects (e.g. a
      restored checkpoint; replicated over the mesh); identity on one device.
  """
  networks: networks_lib.PPONetworks
  env: Any
  optimizer: optax.GradientTransformation
  init: Callable
  reset: Callable
  unroll: Callable
  training_step: Callable
  mesh: Optional[jax.sharding.Mesh] = None
  place: Callable = lambda ts: ts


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

  return _take_minibatches(rollout, perm, num_minibatches)


def _take_minibatches(rollout: losses.Rollout, env_index: jax.Array,
                      num_minibatches: int) -> losses.Rollout:
  """Envs `env_index` (in that order) split into M minibatches along the env axis."""

  def split_envs(x, axis):
    x = jnp.take(x, env_index, axis=axis)
    x = jnp.reshape(x, x.shape[:axis] + (num_minibatches, -1) + x.shape[axis + 1:])
    return jnp.moveaxis(x, axis, 0)

  return losses.Rollout(
      transitions=jax.tree.map(lambda x: split_envs(x, 1), rollout.transitions),
      initial_carry=jax.tree.map(lambda x: split_envs(x, 0), rollout.initial_carry),
      bootstrap_obs=jax.tree.map(lambda x: split_envs(x, 0), rollout.bootstrap_obs))


def shard_of_minibatches(rollout: losses.Rollout, key: jax.Array, num_minibatches: int,
                         num_shards: int, shard_index: jax.Array) -> losses.Rollout:
  """This shard's part of every minibatch of `shuffle_minibatches(rollout, key, ...)`.

  `rollout` holds all B envs; with the same key, minibatch m of `shuffle_minibatches` is the
  concatenation over shards s = 0..N-1 of minibatch m here: [T, B, ...] -> [M, T, B / (M N), ...]
  (initial carry and bootstrap observation [B, ...] -> [M, B / (M N), ...]).

  Args:
    rollout: `Rollout` of the whole batch, [T, B] transitions.
    key: the epoch's shuffle key (the same on every shard).
    num_minibatches: M; M * N must divide B.
    num_shards: N.
    shard_index: () int, this shard's index in [0, N).
  """
  num_envs = rollout.transitions.reward.shape[1]
  perm = jax.random.permutation(key, num_envs)
  mine = jnp.reshape(perm, (num_minibatches, num_shards, -1))[:, shard_index]
  mine = jnp.reshape(mine, (-1,))

  return _take_minibatches(rollout, mine, num_minibatches)


ENV_AXIS = "envs"  # mesh axis name of data-parallel training


def resolve_devices(spec: Union[int, str] = 1) -> list:
  """The devices of data-parallel training: `spec` ("all" or N) local devices of every process.

  Ordered process by process, so process p owns a contiguous block of the global env batch
  (after `jax.distributed.initialize`, B = num_processes * N * envs per device).

  Raises:
    ValueError: N is not positive or above `jax.local_device_count()`.
  """
  local = jax.local_device_count()
  n = local if str(spec).strip().lower() == "all" else int(spec)
  if not 1 <= n <= local:
    raise ValueError(f"--devices {spec}: this process has {local} local device(s) "
                     f"({jax.local_devices()[0].platform})")
  by_process: Dict[int, list] = {}
  for d in jax.devices():
    by_process.setdefault(d.process_index, []).append(d)
  return [d for p in sorted(by_process) for d in sorted(by_process[p], key=lambda d: d.id)[:n]]


def initialize_distributed() -> None:
  """Multi-host start: `jax.distributed.initialize()`, before any device is used.

  jax 0.10 itself reads only JAX_COORDINATOR_ADDRESS ("host:port" of process 0; also
  JAX_COORDINATOR_PORT, JAX_LOCAL_DEVICE_IDS) and otherwise auto-detects SLURM, Open MPI
  (mpirun), Kubernetes and Cloud TPU. On a bare cluster set JAX_NUM_PROCESSES and JAX_PROCESS_ID
  as well: this function passes them on (as `num_processes` / `process_id`).
  """
  kwargs = {}
  for var, arg in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
    if os.environ.get(var, "").strip():
      kwargs[arg] = int(os.environ[var])
  jax.distributed.initialize(**kwargs)


def _action_noise(key: jax.Array, shape, axis_name: Optional[str]) -> jax.Array:
  """Standard normal action noise of this device's envs, shape (b, nu).

  Under `shard_map` every device draws the (N b, nu) noise of the whole batch from the same key
  and keeps its own rows, so env i gets the same noise for any device count (N b nu normals per
  step per device, negligible next to an env step).
  """
  if axis_name is None:
    return jax.random.normal(key, shape)
  rows = shape[0]
  full = jax.random.normal(key, (rows * jax.lax.axis_size(axis_name),) + tuple(shape[1:]))
  return jax.lax.dynamic_slice_in_dim(full, jax.lax.axis_index(axis_name) * rows, rows)


def make_ppo(env, cfg: PPOConfig, devices: Optional[Sequence[Any]] = None) -> PPO:
  """Builds the networks, the batched env and the jitted update for `env` (a single env).

  Args:
    env: a single env following the `train.envs` contract.
    cfg: the run's config; `cfg.num_envs` is the global batch B.
    devices: more than one device (e.g. `resolve_devices("all")`) trains data-parallel over them
      (see the module docstring); None or one device is the single-device path.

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
  nets = networks_lib.make_networks(cfg.network, env.observation_size, env.action_size,
                                    env.action_scale)
  train_env = wrappers.wrap_for_training(env, cfg.episode_length, cfg.action_repeat,
                                         cfg.full_reset)
  # The actor and the critic are clipped separately: a large supervised (or value) gradient
  # must not shrink the other network's step through a shared global norm.
  clip = optax.clip_by_global_norm(cfg.max_grad_norm)
  optimizer = optax.chain(
      optax.multi_transform({"policy": clip, "value": clip},
                            {"policy": "policy", "value": "value"}),
      optax.adam(cfg.learning_rate))
  obs_keys = ("state", "privileged_state")

  def init(key: jax.Array) -> TrainingState:
    key, k_params = jax.random.split(key)
    params = networks_lib.init_params(nets, k_params)
    normalizer = {k: networks_lib.init_statistics(nets.observation_size[k][-1])
                  for k in obs_keys}
    return TrainingState(params=params, opt_state=optimizer.init(params),
                         normalizer=normalizer, env_steps=jnp.zeros((), jnp.int64
                         if jax.config.jax_enable_x64 else jnp.int32),
                         update_steps=jnp.zeros((), jnp.int32), rng=key)

  def reset(key: jax.Array) -> RolloutState:
    env_state = train_env.reset(jax.random.split(key, cfg.num_envs))
    return RolloutState(env_state, networks_lib.init_carry(cfg.network, (cfg.num_envs,)),
                        jnp.ones((cfg.num_envs,)))

  def unroll(policy_params, normalizer, rollout_state: RolloutState, key: jax.Array,
             axis_name: Optional[str] = None):
    """T env steps of the B envs; returns ([T, B] rollout, new state, episode stats).

    With `axis_name` (inside `shard_map`), B is this device's envs and the action noise is its
    rows of the whole batch's noise; the stats are this device's sums.
    """
    def step(carry, key_t):
      env_state, policy_carry, start = carry
      policy_carry = networks_lib.reset_carry(policy_carry, start, cfg.network)
      obs = networks_lib.normalize(normalizer["state"], env_state.obs["state"],
                                   cfg.network.obs_clip)
      policy_carry, mean, log_std = nets.actor.apply(policy_params, policy_carry, obs)
      action = mean + jnp.exp(log_std) * _action_noise(key_t, mean.shape, axis_name)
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
      return (next_state, policy_carry, next_state.done), (transition, stats)

    env_state, carry, start = rollout_state
    # Stored carry = the one step 0 consumes, so replay starts exactly where the rollout did.
    initial_carry = networks_lib.reset_carry(carry, start, cfg.network)
    (env_state, carry, start), (transitions, stats) = jax.lax.scan(
        step, (env_state, initial_carry, start), jax.random.split(key, cfg.unroll_length))
    rollout = losses.Rollout(transitions, initial_carry, env_state.obs)
    stats = jax.tree.map(jnp.sum, stats)
    return rollout, RolloutState(env_state, carry, start), stats

  grad_fn = jax.value_and_grad(losses.compute_loss, has_aux=True)

  def sgd_step(carry, minibatch: losses.Rollout):
    params, opt_state, normalizer = carry
    (_, metrics), grads = grad_fn(params, normalizer, minibatch, nets, cfg)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    params = {**params, "policy": networks_lib.project_params(params["policy"], cfg.network)}
    metrics["grad_norm"] = optax.tree.norm(grads)
    return (params, opt_state, normalizer), metrics

  def make_training_step(unroll_fn, gather_fn, minibatch_fn):
    """One update from its three device-dependent parts: `unroll_fn` as `unroll`,
    `gather_fn(rollout) -> rollout` (the whole batch for the normalizer and the minibatches),
    `minibatch_fn(rollout, key) -> [M, ...] minibatches`."""
    def training_step(ts: TrainingState, rs: RolloutState):
      rng, k_unroll, k_sgd = jax.random.split(ts.rng, 3)
      rollout, rs, stats = unroll_fn(ts.params["policy"], ts.normalizer, rs, k_unroll)
      whole = gather_fn(rollout)
      # Value targets and advantages once, from the critic before this update's epochs.
      whole = losses.with_targets(ts.params, ts.normalizer, whole, nets, cfg)
      # The loss normalizes with the statistics the rollout used, so the first epoch's ratio is
      # exactly 1; the new observations enter the statistics afterwards.
      (params, opt_state, _), metrics = jax.lax.scan(
          lambda c, k: jax.lax.scan(sgd_step, c, minibatch_fn(whole, k)),
          (ts.params, ts.opt_state, ts.normalizer),
          jax.random.split(k_sgd, cfg.num_updates_per_batch))
      normalizer = ts.normalizer
      if cfg.normalize_observations:
        normalizer = {k: networks_lib.update_statistics(normalizer[k], whole.transitions.obs[k])
                      for k in obs_keys}
      metrics = jax.tree.map(jnp.mean, metrics)
      metrics.update({f"episode/{k}": v for k, v in stats.items()})
      metrics["rollout/reward"] = jnp.mean(rollout.transitions.reward)
      ts = TrainingState(params=params, opt_state=opt_state, normalizer=normalizer,
                         env_steps=ts.env_steps + cfg.steps_per_update,
                         update_steps=ts.update_steps + 1, rng=rng)
      return ts, rs, metrics
    return training_step

  if num_shards == 1:
    training_step = jax.jit(make_training_step(
        unroll, lambda r: r, lambda r, k: shuffle_minibatches(r, k, cfg.num_minibatches)))
    # `init` and `reset` are jitted (op-by-op they would compile hundreds of tiny programs, which
    # costs minutes on a GPU), and every state they or `place` give is committed to the device:
    # the first update then sees the same argument shardings as every later one and compiles once.
    device = jax.devices()[0]
    place = lambda tree: jax.device_put(tree, device)
    init_jit, reset_jit = jax.jit(init), jax.jit(reset)
    return PPO(nets, train_env, optimizer, lambda key: place(init_jit(key)),
               lambda key: place(reset_jit(key)), unroll, training_step, place=place)
  return _data_parallel(PPO(nets, train_env, optimizer, init, reset, unroll, None), cfg,
                        devices, make_training_step)


def _data_parallel(ppo: PPO, cfg: PPOConfig, devices: Sequence[Any],
                   make_training_step: Callable) -> PPO:
  """`ppo` over a 1-D mesh of `devices`: replicated `TrainingState`, env-sharded `RolloutState`."""
  P = jax.sharding.PartitionSpec
  mesh = jax.sharding.Mesh(np.asarray(devices), (ENV_AXIS,))
  num_shards = len(devices)
  local_envs = cfg.num_envs // num_shards
  replicated = jax.sharding.NamedSharding(mesh, P())
  by_env = P(ENV_AXIS)
  shard_map = functools.partial(jax.shard_map, mesh=mesh)

  def local_reset(keys):
    return RolloutState(ppo.env.reset(keys), networks_lib.init_carry(cfg.network, (local_envs,)),
                        jnp.ones((local_envs,)))

  # The same (B, 2) keys as the single-device `reset`; device d resets envs [d b, (d + 1) b).
  reset_jit = jax.jit(lambda key: shard_map(local_reset, in_specs=by_env, out_specs=by_env)(
      jax.random.split(key, cfg.num_envs)))

  def local_unroll(policy_params, normalizer, rs, key):
    rollout, rs, stats = ppo.unroll(policy_params, normalizer, rs, key, ENV_AXIS)
    return rollout, rs, jax.lax.psum(stats, ENV_AXIS)

  rollout_spec = losses.Rollout(transitions=P(None, ENV_AXIS), initial_carry=by_env,
                                bootstrap_obs=by_env)
  unroll = shard_map(local_unroll, in_specs=(P(), P(), by_env, P()),
                     out_specs=(rollout_spec, by_env, P()))

  def gather(rollout):
    # Once per update: every device holds the whole [T, B] rollout (B/N x the memory of its own).
    return jax.lax.with_sharding_constraint(rollout, replicated)

  def local_minibatches(whole, key):
    return shard_of_minibatches(whole, key, cfg.num_minibatches, num_shards,
                                jax.lax.axis_index(ENV_AXIS))

  minibatches = shard_map(
      local_minibatches, in_specs=(P(), P()),
      out_specs=losses.Rollout(transitions=P(None, None, ENV_AXIS),
                               initial_carry=P(None, ENV_AXIS), bootstrap_obs=P(None, ENV_AXIS)))
  env_sharding = jax.sharding.NamedSharding(mesh, by_env)
  training_step = jax.jit(make_training_step(unroll, gather, minibatches),
                          in_shardings=(replicated, env_sharding),
                          out_shardings=(replicated, env_sharding, replicated))

  def place(ts: TrainingState) -> TrainingState:
    """Replicates a host-side state (identical on every process) over the mesh."""
    def put(x):
      x = np.asarray(jax.device_get(x))
      return jax.make_array_from_callback(x.shape, replicated, lambda index: x[index])
    return jax.tree.map(put, ts)

  # The jitted init of one device (bit-identical initial params), then replicated.
  init_jit = jax.jit(ppo.init)
  return ppo._replace(init=lambda key: place(init_jit(key)),
                      reset=lambda key: reset_jit(np.asarray(key)), unroll=ppo.unroll,
                      training_step=training_step, mesh=mesh, place=place)


def make_evaluator(env, networks: networks_lib.PPONetworks, cfg: PPOConfig) -> Callable:
  """`(policy_params, normalizer, key) -> metrics`: Brax-style evaluation of the mean action.

  Runs `cfg.eval_episodes` episodes of the unwrapped `env` for `cfg.eval_length` steps (no
  auto-reset; an episode counts until its first `done`). Returns `eval/success` (share of episodes
  with no termination), `eval/return` (summed reward), `eval/length` (steps survived) and, for
  every scalar env metric, `eval/<name>` averaged over the steps each episode was alive. Jitted
  once; non-finite metrics count as 0 so a diverged episode cannot poison the means.
  """
  length = int(cfg.eval_length or cfg.episode_length)
  n = int(cfg.eval_episodes)
  clip = networks.config.obs_clip

  def run(policy_params, normalizer, key):
    states = jax.vmap(env.reset)(jax.random.split(key, n))
    carry = networks_lib.init_carry(cfg.network, (n,))
    zero = jnp.zeros((n,))
    sums = jax.tree.map(lambda _: zero, states.metrics)

    def body(c, _):
      s, carry, alive, ret, sums = c
      obs = networks_lib.normalize(normalizer["state"], s.obs["state"], clip)
      carry, mean, _ = networks.actor.apply(policy_params, carry, obs)
      s = jax.vmap(env.step)(s, mean)
      finite = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)
      ret = ret + alive * finite(s.reward)
      sums = jax.tree.map(lambda a, m: a + alive * finite(m), sums, s.metrics)
      steps = alive
      alive = alive * (1.0 - s.done)
      # A finished episode restarts from its first state: its steps no longer count, and a
      # fallen robot would otherwise keep the batch's contact solver at its iteration limit.
      s = jax.tree.map(lambda a, b: jnp.where(
          jnp.reshape(alive > 0, alive.shape + (1,) * (a.ndim - 1)), a, b), s, states)
      return (s, carry, alive, ret, sums), steps

    (_, _, alive, ret, sums), steps = jax.lax.scan(
        body, (states, carry, jnp.ones((n,)), zero, sums), None, length=length)
    survived = jnp.sum(steps, axis=0)
    out = {"eval/success": jnp.mean(alive), "eval/return": jnp.mean(ret),
           "eval/length": jnp.mean(survived)}
    out.update({f"eval/{k}": jnp.sum(v) / jnp.maximum(jnp.sum(survived), 1.0)
                for k, v in sums.items()})
    return out

  return jax.jit(run)


def eval_steps(cfg: PPOConfig) -> list:
  """Env-step marks at which `train` evaluates: `num_evals` evenly spaced, ending at the end."""
  if cfg.num_evals <= 0:
    return []
  if cfg.num_evals == 1:
    return [cfg.num_timesteps]
  return [round(i * cfg.num_timesteps / (cfg.num_evals - 1)) for i in range(cfg.num_evals)]


class EpisodeTracker:
  """Turns per-update sums of finished episodes into means, keeping the last value when no
  episode finished in an update."""

  def __init__(self):
    self.values = {"return": float("nan"), "length": float("nan"), "success": float("nan")}

  def __call__(self, metrics: Dict[str, float]) -> Dict[str, float]:
    out = {k: v for k, v in metrics.items() if not k.startswith("episode/")}
    n = metrics.get("episode/done", 0.0)
    if n > 0:
      for k in self.values:
        self.values[k] = metrics[f"episode/{k}"] / n
    out["episode/count"] = n
    out.update({f"episode/{k}": v for k, v in self.values.items()})
    return out


class TrainResult(NamedTuple):
  """Output of `train`: the final state, the PPO functions and every update's metrics."""
  training_state: TrainingState
  ppo: PPO
  metrics: list


def train(env, cfg: PPOConfig, *, initial_state: Optional[TrainingState] = None,
          progress_fn: Optional[Callable[[int, Dict[str, float]], None]] = None,
          checkpoint_fn: Optional[Callable[[TrainingState], None]] = None,
          ppo: Optional[PPO] = None) -> TrainResult:
  """Trains until `cfg.num_timesteps` env steps.

  Args:
    env: a single env following the `train.envs` contract.
    cfg: the run's config.
    initial_state: a restored `TrainingState` to continue from (envs are reset).
    progress_fn: called after every update with (env_steps, metrics of that update).
    checkpoint_fn: called with the state every `cfg.checkpoint_every` updates and at the end.
    ppo: reuse a `make_ppo(env, cfg)` (saves a compile); pass `make_ppo(env, cfg, devices)` to
      train data-parallel.

  Returns:
    `TrainResult`.
  """
  ppo = ppo or make_ppo(env, cfg)
  ts = (ppo.place(initial_state) if initial_state is not None
        else ppo.init(jax.random.PRNGKey(cfg.seed)))
  reset_key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), int(ts.update_steps))
  rs = ppo.reset(reset_key)
  tracker = EpisodeTracker()
  history = []
  last_saved = int(ts.update_steps)
  start = int(ts.env_steps)
  # A fresh run evaluates at step 0 too; a resumed one only at the marks still ahead.
  marks = [m for m in eval_steps(cfg) if m > start or m == start == 0]
  evaluator = make_evaluator(env, ppo.networks, cfg) if marks else None
  eval_key = jax.random.PRNGKey(cfg.seed + 2)

  def evaluate(ts) -> Dict[str, float]:
    t0 = time.time()
    out = evaluator(ts.params["policy"], ts.normalizer, eval_key)
    out = {k: float(v) for k, v in jax.device_get(out).items()}
    out["eval/wall_s"] = time.time() - t0
    out["eval/env_steps"] = int(ts.env_steps)
    return out

  pending_eval = {}
  if marks and marks[0] == 0:
    marks.pop(0)
    pending_eval = evaluate(ts)
  t_last, steps_last = time.time(), int(ts.env_steps)
  while int(ts.env_steps) < cfg.num_timesteps:
    ts, rs, metrics = ppo.training_step(ts, rs)
    metrics = tracker({k: float(v) for k, v in jax.device_get(metrics).items()})
    steps = int(ts.env_steps)
    now = time.time()
    # Training throughput only: the time spent in evaluations is not counted.
    metrics["steps_per_second"] = (steps - steps_last) / max(now - t_last, 1e-9)
    metrics["env_steps"] = steps
    metrics["update"] = int(ts.update_steps)
    metrics.update(pending_eval)
    pending_eval = {}
    if marks and steps >= marks[0]:  # the last mark is num_timesteps: the final update evaluates
      marks = [m for m in marks if m > steps]
      metrics.update(evaluate(ts))
    t_last, steps_last = time.time(), steps
    history.append(metrics)
    if progress_fn is not None:
      progress_fn(steps, metrics)
    if checkpoint_fn is not None and int(ts.update_steps) % cfg.checkpoint_every == 0:
      checkpoint_fn(ts)
      last_saved = int(ts.update_steps)
  if checkpoint_fn is not None and int(ts.update_steps) != last_saved:
    checkpoint_fn(ts)
  return TrainResult(ts, ppo, history)


def make_policy(ppo: PPO, ts: TrainingState, deterministic: bool = True):
  """`(carry, obs dict, key) -> (carry, action)` for B envs from a training state."""
  nets = ppo.networks

  def policy(carry, obs, key=None):
    x = networks_lib.normalize(ts.normalizer["state"], obs["state"], nets.config.obs_clip)
    carry, mean, log_std = nets.actor.apply(ts.params["policy"], carry, x)
    if deterministic:
      return carry, mean
    return carry, mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)

  return policy
