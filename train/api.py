"""In-process training: `train.train(robot=..., method=..., out=..., progress_fn=...)`.

As Brax's `ppo.train(..., progress_fn=...)`: one call builds the env and the learner, trains, and
calls `progress_fn(env_steps, metrics)` after every update (and for every evaluation that lands
after its update), so that a notebook can draw live learning curves:

    import train

    def progress(step, metrics):
      print(step, metrics["episode/success"])

    out = train.train(robot="kangaroo", method="bor", num_timesteps=1024, out="runs/k",
                      overwrite=True, progress_fn=progress)
    out.export_dir     # the exported policy, for train.evaluate / train.replay / train.export

`python -m train.run` is the command line over this function; everything it writes into `out`
(config.json, metrics.jsonl, TensorBoard events, checkpoints, exports) is written the same way
here, and a folder holding a run needs `resume=True` or `overwrite=True` the same way. Bad input
raises `TrainError` with a one-line message before anything compiles.

On a terminal (or in a Jupyter kernel) a progress bar with the remaining time follows the
training (tqdm), after a line that says what is compiling; `progress_bar=False` turns it off,
`verbose=False` the per-update lines too.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional

import jax

from train import checkpoint
from train import config as config_lib
from train import envs
from train import export as export_lib
from train import parallel
from train import params
from train import ppo as ppo_lib
from train import trainer


class TrainError(ValueError):
  """Input that training cannot take (a bad config value, a refused output folder, ...)."""


class TrainOutput(NamedTuple):
  """What `train` returns."""
  training_state: ppo_lib.TrainingState  # the final state (parameters, normalizer, counters)
  config: ppo_lib.PPOConfig  # the resolved config, as written to `out`/config.json
  out: str  # the run folder
  export_dir: Optional[str]  # `out`/export (None on processes other than 0)
  metrics: List[Dict[str, float]]  # every update's metrics (and late evaluations' rows)


DEFAULT_CACHE = os.path.join("~", ".cache", "mjx_dcm", "jax")
# What a checkpoint's state is built from: a resume keeps them.
RESUME_FIXED = ("robot", "method", "residual", "network", "normalize_observations",
                "learning_rate_schedule")
RUN_OUTPUTS = ("checkpoints", "exports", "export", "tb", "metrics.jsonl", "config.json")


def compile_cache_dir(flag: Optional[str]) -> Optional[str]:
  """The persistent compilation cache folder of `flag` (None: off).

  The flag's folder, else $JAX_COMPILATION_CACHE_DIR, else `DEFAULT_CACHE`; "off" (or "none",
  "") disables the cache.
  """
  value = flag if flag is not None else os.environ.get("JAX_COMPILATION_CACHE_DIR", DEFAULT_CACHE)
  if value.strip().lower() in ("off", "none", ""):
    return None
  return os.path.abspath(os.path.expanduser(value))


def enable_compile_cache(path: Optional[str]) -> None:
  """Points JAX's persistent compilation cache at `path` (None: off) before anything compiles.

  Raises:
    TrainError: the folder cannot be created.
  """
  if path is None:
    jax.config.update("jax_enable_compilation_cache", False)
    return
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:
    raise TrainError(f"--compile-cache {path}: {e.strerror}") from None
  jax.config.update("jax_enable_compilation_cache", True)
  jax.config.update("jax_compilation_cache_dir", path)
  # Cache every program, however small and quick to compile (as MuJoCo Playground does): a warm
  # start then compiles nothing, the training state's init and the envs' reset included.
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


def default_config(robot: str, method: str, overrides: Dict[str, Any]) -> ppo_lib.PPOConfig:
  """The preset of `method`, the env's recommended settings on this JAX backend (a GPU trains
  thousands of envs, a CPU a few; `train.params`), then `overrides` (dotted keys, strings
  parsed) on top.

  Raises:
    config.ConfigError: an unknown env, key or a bad value.
  """
  defaults = params.ppo_defaults(robot, jax.default_backend(), overrides.get("num_envs"))
  return ppo_lib.make_config(method, robot, **{**defaults, **overrides})


def resolve_config(robot: str, method: Optional[str], out: str, *, resume: bool = False,
                   overrides: Optional[Mapping[str, Any]] = None) -> ppo_lib.PPOConfig:
  """The preset (or, on `resume`, the config saved in `out`) with `overrides` on top.

  Args:
    robot: env name (`train.envs.robot_name` form).
    method: preset name (None: "bor", or the saved run's on resume).
    out: run folder.
    resume: start from `out`/config.json; the robot and method must match it and
      `RESUME_FIXED` fields cannot change.
    overrides: dotted key -> value (`train.config.override`).

  Raises:
    TrainError: an unknown key, a bad value, or a resume that the saved run does not allow.
  """
  overrides = dict(overrides or {})
  saved = os.path.join(out, "config.json")
  try:
    if resume:
      if not os.path.exists(saved):
        raise TrainError(f"--resume: {out} holds no run (no config.json)")
      try:
        with open(saved) as f:
          saved_dict = json.load(f)
      except (OSError, ValueError) as e:
        raise TrainError(f"--resume: {saved} does not read as JSON ({e})") from None
      cfg = ppo_lib.config_from_dict(saved_dict)
      if method is not None and method != cfg.method:
        raise TrainError(f"--method {method} differs from the saved run's {cfg.method}")
      if robot != cfg.robot:
        raise TrainError(f"--robot {robot} differs from the saved run's {cfg.robot}")
      new = config_lib.override(cfg, overrides)
      for name in RESUME_FIXED:
        if getattr(new, name) != getattr(cfg, name):
          raise TrainError(f"--resume cannot change {name} (the checkpoint holds the saved "
                           "run's); start a new run in another --out instead")
      return new
    return default_config(robot, method or "bor", overrides)
  except config_lib.ConfigError as e:
    raise TrainError(str(e)) from None


def format_metrics(m: Dict[str, float]) -> str:
  """One log line of an update's (or a late evaluation's) metrics."""
  if "update" not in m:  # an evaluation that finished after its step's update was logged
    return (f"eval@{m['eval/env_steps']:,}: success {m['eval/success']:.2f}, return "
            f"{m['eval/return']:.1f} (compiled in the background in "
            f"{m['time/first_eval_compile_s']:.0f} s)")
  return (f"update {m['update']:5d} | steps {m['env_steps']:>11,d} | "
          f"{m['steps_per_second']:>9,.0f} steps/s | return {m['episode/return']:8.3f} | "
          f"success {m['episode/success']:5.2f} | loss {m['loss/total']:8.4f} "
          f"(policy {m['loss/policy']:7.4f} value {m['loss/value']:8.4f} "
          f"entropy {m['loss/entropy']:7.3f} sup {m['loss/sup']:8.4f})"
          + (f" | eval@{m['eval/env_steps']:,}: success {m['eval/success']:.2f}, return "
             f"{m['eval/return']:.1f}" if "eval/success" in m else ""))


def _earlier_run(out: str) -> List[str]:
  """What of a run `out` holds (names of `RUN_OUTPUTS`)."""
  return [n for n in RUN_OUTPUTS if os.path.exists(os.path.join(out, n))]


def _clear_earlier_run(out: str, log: Callable[[str], None]) -> None:
  """`overwrite`: the earlier run in `out` goes (its checkpoints, exports, TensorBoard events
  and metrics), so that nothing of it can mix with the new run's."""
  found = _earlier_run(out)
  if not found:
    return
  log(f"--overwrite: replacing the earlier run in {out} ({', '.join(found)})")
  for n in found:
    path = os.path.join(out, n)
    if os.path.isdir(path):
      shutil.rmtree(path)
    else:
      os.remove(path)


def _truncate_metrics(path: str, max_step: int) -> None:
  """Drops metrics lines written after the checkpoint being resumed from, and lines that do not
  parse (a line cut short by a kill), with a warning."""
  if not os.path.exists(path):
    return
  kept, torn = [], 0
  with open(path) as f:
    for line in f:
      if not line.strip():
        continue
      try:
        row = json.loads(line)
        step = int(row["env_steps"])
      except (ValueError, KeyError, TypeError):
        torn += 1
        continue
      if step <= max_step:
        kept.append(line if line.endswith("\n") else line + "\n")
  if torn:
    print(f"warning: dropped {torn} unreadable line(s) of {path}", file=sys.stderr, flush=True)
  with open(path, "w") as f:
    f.writelines(kept)


def _prune_exports(out: str, keep) -> None:
  """`exports/<step>` follows the checkpoints' retention: only the kept steps' policies stay."""
  root = os.path.join(out, "exports")
  if not os.path.isdir(root):
    return
  for name in os.listdir(root):
    if name.isdigit() and int(name) not in keep:
      shutil.rmtree(os.path.join(root, name), ignore_errors=True)


def _robot_source(robot: str) -> Dict[str, Any]:
  """Where an MJCF robot came from (its file's SHA-256), for the export; {} for a named robot."""
  if not robot.endswith(".xml") or not os.path.isfile(robot):
    return {}
  import hashlib  # pylint: disable=g-import-not-at-top
  with open(robot, "rb") as f:
    return {"robot_sha256": hashlib.sha256(f.read()).hexdigest()}


def _in_notebook() -> bool:
  return "ipykernel" in sys.modules


class _Progress:
  """The terminal side of training: log lines, and a tqdm bar with the remaining time.

  The bar starts at the first update, after compiling, so that its rate and remaining time
  count training alone.
  """

  def __init__(self, total: int, verbose: bool, bar: Optional[bool]):
    self.total, self.verbose = total, verbose
    if bar is None:  # a terminal or a notebook; not a log file or a pipe
      bar = verbose and (sys.stderr.isatty() or _in_notebook())
    self.want_bar = bar
    self.bar = None

  def log(self, text: str) -> None:
    if not self.verbose:
      return
    if self.bar is not None:
      self.bar.write(text, file=sys.stdout)
    else:
      print(text, flush=True)

  def update(self, steps: int, metrics: Dict[str, float]) -> None:
    if "update" not in metrics:
      return
    if self.want_bar and self.bar is None:
      from tqdm import tqdm  # pylint: disable=g-import-not-at-top
      # Starts at the first update's steps: its rate and remaining time exclude compiling.
      self.bar = tqdm(total=self.total, initial=min(steps, self.total), unit="step",
                      unit_scale=True, dynamic_ncols=True, desc="training", file=sys.stderr,
                      smoothing=0.1)
    if self.bar is not None:
      self.bar.update(max(0, min(steps, self.total) - self.bar.n))
      self.bar.set_postfix_str(
          f"return {metrics['episode/return']:.2f} success {metrics['episode/success']:.2f} "
          f"{metrics['steps_per_second']:,.0f} steps/s")

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()
      self.bar = None


# tensorboardX's optional integrations that a run's scalars never use: it imports torch (for
# tensor types) and boto3 (for s3:// folders) when they are installed, and torch alone took 7.3 s
# of a GPU run's setup on an H200 host (`time/setup_s`).
_TENSORBOARD_UNUSED = ("torch", "boto3")


def summary_writer(logdir: str):
  """tensorboardX's `SummaryWriter` for the local folder `logdir`, imported without its optional
  torch and S3 support (`_TENSORBOARD_UNUSED`) unless the process has imported them already.
  The scalars it writes are the same."""
  blocked = [m for m in _TENSORBOARD_UNUSED if m not in sys.modules]
  for m in blocked:
    sys.modules[m] = None  # `import m` raises ImportError, which tensorboardX handles
  try:
    from tensorboardX import SummaryWriter  # pylint: disable=g-import-not-at-top
  finally:
    for m in blocked:
      if m in sys.modules and sys.modules[m] is None:
        del sys.modules[m]
  return SummaryWriter(logdir)


def train(robot: str = "kangaroo", method: Optional[str] = None, *, out: str,
          num_envs: Optional[int] = None, num_timesteps: Optional[int] = None,
          seed: Optional[int] = None, beta: Optional[float] = None,
          overrides: Optional[Mapping[str, Any]] = None, resume: bool = False,
          overwrite: bool = False, devices: Any = 1,
          progress_fn: Optional[Callable[[int, Dict[str, float]], None]] = None,
          compile_cache: Optional[str] = None, verbose: bool = True,
          progress_bar: Optional[bool] = None) -> TrainOutput:
  """Trains a policy and writes the run into `out` (module docstring).

  Args:
    robot: env name (`train.envs.names()`) or an MJCF biped's path (.xml).
    method: "bor" (the default), "or", "resrl" or "il" (`train.ppo.METHODS`).
    out: run folder.
    num_envs, num_timesteps, seed, beta: the config's `num_envs`, `num_timesteps`, `seed` and
      `env.beta` (None: the defaults of this backend, `train.params`, or the saved run's).
    overrides: any other config field by its dotted key (`train.config.override`), e.g.
      {"unroll_length": 16, "network.lstm_sizes": "64,64", "env.rewards.dcm": "20,10"}.
    resume: continue the run in `out` from its newest intact checkpoint.
    overwrite: replace the run that `out` holds.
    devices: local devices to train on, data-parallel: an int or "all".
    progress_fn: called with (env_steps, metrics) after every update, as Brax's.
    compile_cache: JAX's persistent compilation cache folder (None: $JAX_COMPILATION_CACHE_DIR,
      else `DEFAULT_CACHE`; "off" disables it). Takes effect only if set before the process's
      first compile.
    verbose: print what is compiling and one line per update.
    progress_bar: a tqdm bar (None: on a terminal or in a notebook, when `verbose`).

  Returns:
    `TrainOutput`.

  Raises:
    TrainError: bad input (one line), before anything compiles.
    trainer.NonFiniteLossError: a loss was not finite; the message names the update.
  """
  t_start = time.perf_counter()
  if resume and overwrite:
    raise TrainError("resume and overwrite exclude each other")
  robot = envs.robot_name(robot)
  enable_compile_cache(compile_cache_dir(compile_cache))
  t_backend = time.perf_counter()
  is_main = jax.process_index() == 0  # the first call starts JAX's backend (the GPU's driver)
  setup = {"time/setup_backend_s": time.perf_counter() - t_backend}
  given: Dict[str, Any] = {}
  for key, value in (("num_envs", num_envs), ("num_timesteps", num_timesteps), ("seed", seed),
                     ("env.beta", beta)):
    if value is not None:
      given[key] = value
  for key, value in (overrides or {}).items():
    given[str(key).strip()] = value
  cfg = resolve_config(robot, method, out, resume=resume, overrides=given)
  try:
    devices = parallel.resolve_devices(str(devices))
  except ValueError as e:
    raise TrainError(str(e)) from None
  try:
    os.makedirs(out, exist_ok=True)
  except OSError as e:
    raise TrainError(f"--out {out}: {e.strerror}") from None
  progress = _Progress(cfg.num_timesteps, verbose and is_main, progress_bar)
  if is_main and not resume:
    found = _earlier_run(out)
    if found and not overwrite:
      raise TrainError(f"--out {out} holds a run ({', '.join(found)}); pass --resume to "
                       "continue it or --overwrite to replace it")
    _clear_earlier_run(out, progress.log)
  t_env = time.perf_counter()
  try:
    env = envs.make(cfg.robot, cfg.env, residual=cfg.residual)
  except KeyError as e:
    raise TrainError(e.args[0]) from None
  except ValueError as e:  # e.g. a robot or controller setting that the robot rejects
    raise TrainError(str(e)) from None
  setup["time/setup_env_s"] = time.perf_counter() - t_env
  t_ppo = time.perf_counter()
  try:
    ppo = ppo_lib.make_ppo(env, cfg, devices)
  except ValueError as e:
    raise TrainError(str(e)) from None
  setup["time/setup_ppo_s"] = time.perf_counter() - t_ppo
  # Written once the env and the training setup accept the config: a refused run leaves no
  # config.json behind to block the corrected command.
  config_dict = ppo_lib.config_to_dict(cfg)
  if is_main:
    with open(os.path.join(out, "config.json"), "w") as f:
      json.dump(config_dict, f, indent=2)
  initial_state = None
  metrics_path = os.path.join(out, "metrics.jsonl")
  if resume and checkpoint.steps(out):
    target = ppo.init(jax.random.PRNGKey(cfg.seed))
    try:
      initial_state, _, step = checkpoint.restore_intact(out, target)
    except checkpoint.CheckpointError as e:
      raise TrainError(f"--resume: {e}") from None
    if is_main:
      _truncate_metrics(metrics_path, step)
      _prune_exports(out, set(checkpoint.steps(out)))
    progress.log(f"resumed from {out}/checkpoints/{step} "
                 f"(update {int(initial_state.update_steps)})")
  elif resume:
    progress.log(f"{out} holds no checkpoint yet: starting it from the beginning with its saved "
                 "config")
    if is_main:
      _truncate_metrics(metrics_path, 0)
      shutil.rmtree(os.path.join(out, "exports"), ignore_errors=True)

  writer = summary_writer(os.path.join(out, "tb")) if is_main else None
  metrics_file = open(metrics_path, "a") if is_main else None

  first_update = int(initial_state.update_steps) + 1 if initial_state is not None else 1

  def on_update(step: int, metrics: Dict[str, float]) -> None:
    if is_main:
      if metrics.get("update") == first_update:
        # Setup (the env, the controller, the training setup, a checkpoint to resume) apart from
        # the trainer's compiling (tracing or loading the programs, the envs' reset); of the
        # setup, the backend's start and the env's and the training's construction.
        metrics = {**metrics, "time/setup_s": setup_s, **setup}
        progress.log(f"first update after {time.perf_counter() - t_start:.1f} s (setup "
                     f"{setup_s:.1f} s, compiling {metrics['time/compile_s']:.1f} s)")
      progress.update(step, metrics)
      progress.log(format_metrics(metrics))
      # NaN (no episode finished yet) is written as null, keeping each line strict JSON.
      finite = {k: (v if math.isfinite(v) else None) for k, v in metrics.items()}
      metrics_file.write(json.dumps(finite) + "\n")
      metrics_file.flush()
      for k, v in finite.items():
        if v is not None:
          writer.add_scalar(k, v, step)
    if progress_fn is not None:
      progress_fn(step, metrics)

  def export(ts, directory: str) -> None:
    export_lib.export_policy(
        directory, ppo.networks, ts.acting_policy, ts.normalizer["state"],
        cfg.normalize_observations,
        extra_config={"robot": cfg.robot, **_robot_source(cfg.robot), "method": cfg.method,
                      "residual": cfg.residual,
                      "env_steps": int(ts.env_steps),
                      "env": export_lib.policy_settings(getattr(env, "unwrapped", env))})

  def save(ts) -> None:
    checkpoint.save(out, ts, config_dict, max_to_keep=cfg.keep_checkpoints or None)
    if is_main:  # the policy alone (a few MB), for evaluating the learning curve afterwards
      export(ts, os.path.join(out, "exports", str(int(ts.env_steps))))
      _prune_exports(out, set(checkpoint.steps(out)))

  where = (f" on {len(devices)} devices ({jax.process_count()} process(es) x "
           f"{len(devices) // jax.process_count()}, {cfg.num_envs // len(devices)} envs each)"
           if len(devices) > 1 else "")
  progress.log(f"training {cfg.robot} with {cfg.method}: {cfg.num_envs} envs x "
               f"{cfg.unroll_length} steps per update, to {cfg.num_timesteps:,} steps{where}")
  cache = jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
  progress.log("compiling the rollout and the update"
               + (f" (a configuration compiled before loads from {cache})" if cache else "")
               + "...")
  setup_s = time.perf_counter() - t_start
  try:
    result = trainer.train(env, cfg, initial_state=initial_state, progress_fn=on_update,
                           checkpoint_fn=save, ppo=ppo)
  except trainer.NonFiniteLossError as e:
    last = checkpoint.steps(out)
    raise trainer.NonFiniteLossError(
        f"{e}; " + (f"the newest checkpoint is {out}/checkpoints/{last[-1]}" if last
                    else "no checkpoint was written")) from None
  finally:
    progress.close()
    if is_main:
      metrics_file.close()
      writer.close()
  ts = result.training_state
  export_dir = None
  if is_main:
    export_dir = os.path.join(out, "export")
    export(ts, export_dir)
    progress.log(f"done: {int(ts.env_steps):,} steps; exported policy to {export_dir}")
  return TrainOutput(ts, cfg, out, export_dir, result.metrics)
