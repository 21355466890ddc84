"""The training loop: PPO updates, evaluations, checkpoints (Brax's `ppo.train` counterpart).

`train(env, cfg)` compiles the two halves of an update (`PPO.rollout_step`, `PPO.update_step`)
ahead of time, side by side, and the evaluator in the background from the first update on, so
that neither the first update nor the throughput waits for it. Every update's metrics carry its
timing: `time/rollout_s` (env steps and policy forward passes), `time/update_s` (GAE, the epochs
of SGD, Adam, the normalizer), `time/training_s` (the updates' own time so far), `time/compile_s`
(to the first update) and `time/wall_s` (since `train` started). `steps_per_second` counts
training only. The first update's row also splits `time/compile_s`: `time/init_s` (the training
state's compile and init; on one device, on its own thread beside the traces), `time/reset_s`
(the envs' reset, its trace and compile or load included; on one device these run beside the
traces of both halves) and `time/rollout_compile_s` /
`time/update_compile_s` (each half's compile or load, side by side; with
`PPOConfig.rollout_loop="host"` the rollout's is the longer of its step's and its stacking
program's).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable, Dict, NamedTuple, Optional

import jax
import jax.numpy as jnp

from train import evaluator as evaluator_lib
from train import losses
from train import networks as networks_lib
from train import ppo as ppo_lib
from train import traces


def make_training_evaluator(env, networks: networks_lib.PPONetworks,
                            cfg: ppo_lib.PPOConfig) -> Callable:
  """`((policy_params, normalizer), key) -> Episodes` of the mean action on `cfg.eval_episodes`
  episodes of `cfg.eval_length` steps (0: `episode_length`) of the unwrapped `env`."""
  return evaluator_lib.make_evaluator(env, evaluator_lib.actor_policy(networks),
                                      cfg.eval_episodes, cfg.eval_length or cfg.episode_length)


def eval_steps(cfg: ppo_lib.PPOConfig) -> list:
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


class NonFiniteLossError(FloatingPointError):
  """An update's loss is not finite: training stops there (the state is not saved)."""


class TrainResult(NamedTuple):
  """Output of `train`: the final state, the PPO functions and every update's metrics."""
  training_state: ppo_lib.TrainingState
  ppo: ppo_lib.PPO
  metrics: list


def train(env, cfg: ppo_lib.PPOConfig, *,
          initial_state: Optional[ppo_lib.TrainingState] = None,
          progress_fn: Optional[Callable[[int, Dict[str, float]], None]] = None,
          checkpoint_fn: Optional[Callable[[ppo_lib.TrainingState], None]] = None,
          ppo: Optional[ppo_lib.PPO] = None) -> TrainResult:
  """Trains until `cfg.num_timesteps` env steps.

  Args:
    env: a single env following the `train.envs` contract.
    cfg: the run's config.
    initial_state: a restored `TrainingState` to continue from (envs are reset).
    progress_fn: called after every update with (env_steps, metrics of that update).
    checkpoint_fn: called with the state every `cfg.checkpoint_every` updates and at the end.
      An update whose loss is not finite raises `NonFiniteLossError` before it is saved.
    ppo: reuse a `train.ppo.make_ppo(env, cfg)` (saves a compile); pass
      `make_ppo(env, cfg, devices)` to train data-parallel.

  Returns:
    `TrainResult`.
  """
  ppo = ppo or ppo_lib.make_ppo(env, cfg)
  t_start = time.perf_counter()
  if initial_state is not None:
    ts = ppo.place(initial_state)
    init_s = time.perf_counter() - t_start
  elif ppo.mesh is None:
    # A fresh state is compiled and initialized on its own thread (11 s cold on an H100 host),
    # while the programs below are traced and compiled from its shapes.
    init_key = jax.random.PRNGKey(cfg.seed)
    initializing = _BackgroundCompile(lambda: jax.block_until_ready(ppo.init(init_key)),
                                      "init")
    ts = jax.eval_shape(ppo.init, init_key)
  else:
    ts = ppo.init(jax.random.PRNGKey(cfg.seed))
    init_s = time.perf_counter() - t_start
  # (A fresh state's update_steps is 0.)
  reset_key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1),
                                 int(ts.update_steps) if initial_state is not None else 0)
  # The two halves of an update compile ahead of time, side by side and beside the envs' reset
  # (XLA compiles off the GIL); on one device from the reset's shapes, before it has run.
  env_options = env_compiler_options(cfg)
  if ppo.mesh is None:
    # With the persistent compilation cache on, the traced programs are kept beside it.
    key = traces.run_key(ppo_lib.config_to_dict(cfg), env)
    t_reset = time.perf_counter()
    reset = traces.Program(jax.jit(ppo.reset), (reset_key,), "reset", traces.folder(), key,
                           env_options)
    # The reset compiles while the rollout and the update are traced here, so that its compile
    # is mostly done before the rollout's, the longest, begins.
    resetting = _BackgroundCompile(reset.compile, "reset")
    compiles = start_compiles(ppo, ts, reset.out_shape, key, env_options)
    rs = jax.block_until_ready(ppo.place(resetting.compiled()(reset_key)))
    reset_s = time.perf_counter() - t_reset
    if initial_state is None:
      ts = initializing.compiled()
      init_s = initializing.compile_s
  else:
    key = None  # data-parallel programs are traced every run
    t_reset = time.perf_counter()
    rs = jax.block_until_ready(ppo.reset(reset_key))
    reset_s = time.perf_counter() - t_reset
    compiles = start_compiles(ppo, ts, rs, rollout_options=env_options)
  tracker = EpisodeTracker()
  history = []
  last_saved = int(ts.update_steps)
  start = int(ts.env_steps)
  # A fresh run evaluates at step 0 too; a resumed one only at the marks still ahead.
  marks = [m for m in eval_steps(cfg) if m > start or m == start == 0]
  eval_key = jax.random.PRNGKey(cfg.seed + 2)
  evaluator = None
  pending = []

  def evaluate(policy_params, normalizer, env_steps: int) -> Dict[str, float]:
    t0 = time.perf_counter()
    out = evaluator.compiled()((policy_params, normalizer), eval_key)
    out = {k: float(v) for k, v in jax.device_get(evaluator_lib.training_metrics(out)).items()}
    out["eval/wall_s"] = time.perf_counter() - t0
    out["eval/env_steps"] = int(env_steps)
    out["time/first_eval_compile_s"] = evaluator.compile_s
    return out

  rollout_c, update_c = (c.compiled() for c in compiles)
  compile_s = time.perf_counter() - t_start
  # How the time to the first update splits (its row only): the training state's init, the
  # envs' reset, and each half's compile or load (side by side, so they overlap).
  first_row = {"time/init_s": init_s, "time/reset_s": reset_s,
               "time/rollout_compile_s": compiles[0].compile_s,
               "time/update_compile_s": compiles[1].compile_s}

  # The evaluator compiles in the background while training runs, started once the first
  # update has run, so that neither its compile (cold) nor its load from the persistent cache
  # (warm; beside the first update, it made that update 10 s longer on an H100) shares the
  # first update's time; evaluations that fall due before it is ready wait in `pending` (with the
  # parameters of their step) and run as soon as it is, so neither the first update nor the
  # training throughput waits for it.
  def start_evaluator():
    evaluate_fn = make_training_evaluator(env, ppo.networks, cfg)
    eval_args = ((ts.acting_policy, ts.normalizer), eval_key)
    # Traced (or loaded from disk) on the compile's own thread.
    return _BackgroundCompile(lambda: traces.Program(
        evaluate_fn, eval_args, "evaluator", traces.folder(), key, env_options).compile(),
        "evaluator")

  if marks and marks[0] == 0:
    marks.pop(0)
    pending.append((ts.acting_policy, ts.normalizer, int(ts.env_steps)))
  train_s = 0.0
  while int(ts.env_steps) < cfg.num_timesteps:
    t0 = time.perf_counter()
    rollout, rs, stats = rollout_c(ts, rs)
    jax.block_until_ready(rollout)
    t1 = time.perf_counter()
    ts, metrics = update_c(ts, rollout, stats)
    metrics = tracker({k: float(v) for k, v in jax.device_get(metrics).items()})
    t2 = time.perf_counter()
    train_s += t2 - t0
    steps = int(ts.env_steps)
    # Training throughput only: compiling and evaluating are not counted.
    metrics["steps_per_second"] = cfg.steps_per_update / max(t2 - t0, 1e-9)
    metrics["env_steps"] = steps
    metrics["update"] = int(ts.update_steps)
    metrics["time/rollout_s"] = t1 - t0
    metrics["time/update_s"] = t2 - t1
    metrics["time/training_s"] = train_s
    metrics["time/compile_s"] = compile_s
    if first_row:
      metrics.update(first_row)
      first_row = None
    if marks and steps >= marks[0]:  # the last mark is num_timesteps: the final update evaluates
      marks = [m for m in marks if m > steps]
      pending.append((ts.acting_policy, ts.normalizer, steps))
    last = steps >= cfg.num_timesteps
    if last and pending and evaluator is None:  # a one-update run
      evaluator = start_evaluator()
    while pending and evaluator is not None and (last or evaluator.ready()):
      out = evaluate(*pending.pop(0))
      if out["eval/env_steps"] == steps:
        metrics.update(out)
      else:  # a late evaluation of an earlier step: its own row, before this update's
        out["env_steps"] = out["eval/env_steps"]
        history.append(out)
        if progress_fn is not None:
          progress_fn(out["eval/env_steps"], out)
    metrics["time/wall_s"] = time.perf_counter() - t_start
    history.append(metrics)
    if progress_fn is not None:
      progress_fn(steps, metrics)
    if evaluator is None and (pending or marks):
      evaluator = start_evaluator()
    bad = {k: v for k, v in metrics.items() if k.startswith("loss/") and not math.isfinite(v)}
    if bad:
      raise NonFiniteLossError(
          f"non-finite loss at update {metrics['update']} (env step {steps:,}): "
          + ", ".join(f"{k}={v}" for k, v in sorted(bad.items())))
    if checkpoint_fn is not None and int(ts.update_steps) % cfg.checkpoint_every == 0:
      checkpoint_fn(ts)
      last_saved = int(ts.update_steps)
  if pending:  # no update ran (already at num_timesteps)
    evaluator = evaluator or start_evaluator()
    for p in pending:
      out = evaluate(*p)
      out["env_steps"] = out["eval/env_steps"]
      history.append(out)
      if progress_fn is not None:
        progress_fn(out["eval/env_steps"], out)
  if checkpoint_fn is not None and int(ts.update_steps) != last_saved:
    checkpoint_fn(ts)
  return TrainResult(ts, ppo, history)


class _BackgroundCompile:
  """Runs `compile_fn()` (a compile, returning the compiled program) on a daemon thread."""

  def __init__(self, compile_fn: Callable[[], Callable], name: str = ""):
    self.name = name
    self.compile_s = float("nan")
    self._result = None
    self._error = None
    self._thread = threading.Thread(target=self._run, args=(compile_fn,), daemon=True)
    self._t0 = time.perf_counter()
    self._thread.start()

  def _run(self, compile_fn):
    try:
      self._result = compile_fn()
    except Exception as e:  # pylint: disable=broad-except  (re-raised by `compiled`)
      self._error = e
    self.compile_s = time.perf_counter() - self._t0

  def ready(self) -> bool:
    return not self._thread.is_alive()

  def compiled(self):
    self._thread.join()
    if self._error is not None:
      raise self._error
    return self._result


def env_compiler_options(cfg: ppo_lib.PPOConfig) -> Optional[Dict[str, Any]]:
  """XLA's options for the programs that step the env (`PPOConfig.env_autotune`): no GEMM
  autotuning on a GPU unless the config asks for it; None (XLA's defaults) elsewhere."""
  if cfg.env_autotune or jax.devices()[0].platform not in ("gpu", "cuda", "rocm"):
    return None
  return {"xla_gpu_autotune_level": 0}


def start_compiles(ppo: ppo_lib.PPO, ts: ppo_lib.TrainingState, rs: ppo_lib.RolloutState,
                   trace_key: Optional[str] = None,
                   rollout_options: Optional[Dict[str, Any]] = None):
  """Background compiles of `ppo.rollout_step` and `ppo.update_step` for these states (`rs`
  may be its `jax.eval_shape`); `.compiled()` waits for each. With `trace_key`
  (`traces.fingerprint`) and the persistent compilation cache on, their traced programs are
  kept on disk (`train.traces`) and a later run with the same key does not trace them again.
  `rollout_options`: XLA's options for the rollout (`env_compiler_options`)."""
  folder = traces.folder() if trace_key is not None else None
  if ppo.host_rollout is not None:
    rollout_compile, rollout_shape = _start_host_rollout(ppo.host_rollout, ts, rs, folder,
                                                         trace_key, rollout_options)
  else:
    rollout = traces.Program(ppo.rollout_step, (ts, rs), "rollout_step", folder, trace_key,
                             rollout_options)
    # XLA compiles off the GIL: the update's trace runs meanwhile.
    rollout_compile = _BackgroundCompile(rollout.compile, "rollout_step")
    rollout_shape = rollout.out_shape
  update = traces.Program(ppo.update_step, (ts, rollout_shape[0], rollout_shape[2]),
                          "update_step", folder, trace_key)
  return rollout_compile, _BackgroundCompile(update.compile, "update_step")


def _start_host_rollout(host: ppo_lib.HostRollout, ts, rs, folder, trace_key, options):
  """Background compiles of a host-stepped rollout's two programs (`ppo.HostRollout`; the step
  takes the env state as donated): a `_Joined` whose `.compiled()` is `rollout_step`, and the
  rollout's output shapes."""
  act = traces.Program(host.donating_act(),
                       host.act_args(ts, rs, jax.ShapeDtypeStruct((), jnp.int32)),
                       "rollout_act", folder, trace_key, options,
                       donate_argnums=ppo_lib.ACT_DONATE)
  act_compile = _BackgroundCompile(act.compile, "rollout_act")
  rs_shape, transition, stats = act.out_shape
  steps = host.unroll_length
  finish = traces.Program(jax.jit(host.finish),
                          host.finish_args(rs, (transition,) * steps, (stats,) * steps),
                          "rollout_finish", folder, trace_key)
  finish_compile = _BackgroundCompile(finish.compile, "rollout_finish")
  stacked, initial_carry, total = finish.out_shape
  shape = (losses.Rollout(stacked, initial_carry, rs_shape.env_state.obs), rs_shape,
           total)
  joined = _Joined(host.compose, act_compile, finish_compile)
  return joined, shape


class _Joined:
  """Background compiles whose results `combine(*results)` joins, as one `_BackgroundCompile`
  (its `compile_s` is the longest's)."""

  def __init__(self, combine: Callable, *parts: "_BackgroundCompile"):
    self._combine, self._parts = combine, parts

  @property
  def compile_s(self) -> float:
    return max(p.compile_s for p in self._parts)

  def compiled(self):
    return self._combine(*(p.compiled() for p in self._parts))


def compile_steps(ppo: ppo_lib.PPO, ts: ppo_lib.TrainingState, rs: ppo_lib.RolloutState):
  """`ppo.rollout_step` and `ppo.update_step` compiled for these states, side by side."""
  rollout, update = start_compiles(ppo, ts, rs)
  return rollout.compiled(), update.compiled()


def make_policy(ppo: ppo_lib.PPO, ts: ppo_lib.TrainingState, deterministic: bool = True):
  """`(carry, obs dict, key) -> (carry, action)` for B envs from a training state."""
  nets = ppo.networks

  def policy(carry, obs, key=None):
    x = networks_lib.normalize(ts.normalizer["state"], obs["state"], nets.config.obs_clip)
    carry, mean, log_std = nets.actor.apply(ts.acting_policy, carry, x)
    if deterministic:
      return carry, mean
    return carry, mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)

  return policy
