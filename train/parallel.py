"""Data-parallel training over devices and processes (see docs/multi_gpu.md).

The B envs are split over a 1-D device mesh (axis `ENV_AXIS`), and one update computes the same
numbers as on one device with the same B, up to float summation order:
  - the rollout runs per device (`jax.shard_map`) on B / N envs; each device draws the (B, nu)
    action noise of the whole batch and keeps its rows (`action_noise`), so every env gets the
    noise it would get on one device; episode sums are `psum`med;
  - the rollout is then all-gathered once per update; every device draws the same permutation
    and takes its B / (M N) envs of each of the M minibatches (`shard_of_minibatches`), so
    minibatch m is the same set of envs as on one device;
  - the loss is written on global, env-sharded arrays (XLA SPMD), so its means, the advantage
    normalization and the gradient are over the whole minibatch: the gradient all-reduce is
    inserted by the compiler; params and optimizer state are replicated;
  - the normalizer is updated from the gathered rollout: the single-device computation itself.
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable, Dict, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from train import losses
from train import networks as networks_lib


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


def action_noise(key: jax.Array, shape, axis_name: Optional[str]) -> jax.Array:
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

  return losses.take_minibatches(rollout, mine, num_minibatches)


def data_parallel(ppo: Any, cfg: Any, devices: Sequence[Any], make_steps: Callable,
                  rollout_state: Callable) -> Any:
  """`ppo` (a single-device `train.ppo.PPO` of the global batch) over a 1-D mesh of `devices`:
  replicated `TrainingState`, env-sharded `RolloutState`.

  Args:
    ppo: its `init`, `reset`-free pieces: networks, env, optimizer, init, unroll.
    cfg: the run's `PPOConfig` (num_envs is the global batch).
    devices: the mesh's devices (`resolve_devices`).
    make_steps: `(unroll_fn, gather_fn, minibatch_fn) -> (rollout_step, update_step)`.
    rollout_state: the `RolloutState` constructor `(env_state, carry, episode_start)`.
  """
  P = jax.sharding.PartitionSpec
  mesh = jax.sharding.Mesh(np.asarray(devices), (ENV_AXIS,))
  num_shards = len(devices)
  local_envs = cfg.num_envs // num_shards
  replicated = jax.sharding.NamedSharding(mesh, P())
  by_env = P(ENV_AXIS)
  shard_map = functools.partial(jax.shard_map, mesh=mesh)

  def local_reset(keys):
    return rollout_state(ppo.env.reset(keys), networks_lib.init_carry(cfg.network, (local_envs,)),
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
  rollout_sharding = jax.tree.map(lambda spec: jax.sharding.NamedSharding(mesh, spec),
                                  rollout_spec, is_leaf=lambda x: isinstance(x, P))
  rollout_step, update_step = make_steps(unroll, gather, minibatches)
  rollout_step = jax.jit(rollout_step, in_shardings=(replicated, env_sharding),
                         out_shardings=(rollout_sharding, env_sharding, replicated))
  update_step = jax.jit(update_step, in_shardings=(replicated, rollout_sharding, replicated),
                        out_shardings=(replicated, replicated))

  def place(ts):
    """Replicates a host-side state (identical on every process) over the mesh."""
    def put(x):
      x = np.asarray(jax.device_get(x))
      return jax.make_array_from_callback(x.shape, replicated, lambda index: x[index])
    return jax.tree.map(put, ts)

  # The jitted init of one device (bit-identical initial params), then replicated.
  init_jit = jax.jit(ppo.init)
  return ppo._replace(init=lambda key: place(init_jit(key)),
                      reset=lambda key: reset_jit(np.asarray(key)), unroll=ppo.unroll,
                      rollout_step=rollout_step, update_step=update_step, mesh=mesh,
                      place=place)
