"""Where an env program's compile goes: XLA's phases, from a profiler trace of one cold compile.

Lowers `jax.vmap(env.reset)` and `jax.vmap(env.step)` of a `BipedEnv` at a batch, then compiles
each alone (no persistent cache, one after the other) under `jax.profiler`, and prints, per
program, its compile wall time and the compiler's named phases that took longest (inclusive
times; phases nest, so they overlap, and a phase run by several threads sums their times):
HLO passes, autotuning, LLVM and PTX code generation. `--parts` adds the step's pieces (the
physics' substeps, the two dynamics, the planner, one WBC QP), each compiled apart; `--training`
adds the two halves of a training update at `train.run`'s defaults for the batch (BOR): the
rollout (the env step and the policy's forward pass, scanned over the rollout) and the update,
each compiled alone, as the trainer compiles them side by side with the reset. The compiled
step then runs `--steps` times from the reset's state, so that a flag set that compiles faster is
seen with what it costs at run time.

  XLA_FLAGS=... python benchmarks/compile_profile.py --robot kangaroo --num-envs 8192 \
      [--parts] [--training] [--top 25] [--json FILE]
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def phases(trace_dir: str) -> collections.Counter:
  """Total duration (s) of each named complete event of the trace in `trace_dir`."""
  files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.json.gz"), recursive=True))
  if not files:
    raise RuntimeError(f"no perfetto trace under {trace_dir}")
  with gzip.open(files[-1]) as f:
    trace = json.load(f)
  events = trace["traceEvents"] if isinstance(trace, dict) else trace
  total = collections.Counter()
  for e in events:
    name = e.get("name", "")
    # Python frames and the dispatcher's wrapper spans say nothing about XLA's phases.
    if e.get("ph") == "X" and not name.startswith("$") and name != "TaskDispatcher::dispatch":
      total[name] += e.get("dur", 0) / 1e6
  return total


def profile_compile(name: str, lowered, top: int):
  """(row, compiled) of one cold compile of `lowered` under the profiler."""
  import jax
  trace_dir = tempfile.mkdtemp(prefix=f"compile_{name}_")
  jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
  t0 = time.perf_counter()
  compiled = lowered.compile()
  wall = time.perf_counter() - t0
  jax.profiler.stop_trace()
  total = phases(trace_dir)
  row = {"program": name, "compile_s": round(wall, 2),
         "hlo_lines": lowered.as_text().count("\n"),
         "optimized_lines": compiled.as_text().count("\n"),
         "phases": {k: round(v, 2) for k, v in total.most_common(top)}}
  print(f"\n## {name}: compiled in {wall:.1f} s ({row['hlo_lines']:,} lines lowered, "
        f"{row['optimized_lines']:,} optimized)\n", flush=True)
  print("| phase | s |\n|---|---|")
  for k, v in total.most_common(top):
    print(f"| {k[:90]} | {v:.2f} |")
  sys.stdout.flush()
  return row, compiled


def time_steps(step, state, action, steps: int) -> float:
  """Seconds per call of the compiled `step`, over `steps` calls after two unmeasured ones."""
  import jax
  for _ in range(2):
    state = step(state, action)
  jax.block_until_ready(state)
  t0 = time.perf_counter()
  for _ in range(steps):
    state = step(state, action)
  jax.block_until_ready(state)
  return (time.perf_counter() - t0) / steps


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--robot", default="kangaroo")
  p.add_argument("--num-envs", type=int, default=8192)
  p.add_argument("--parts", action="store_true", help="also compile the step's pieces apart")
  p.add_argument("--training", action="store_true",
                 help="also compile the training update's rollout and update halves apart")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="with --training: a config override of train.run's (repeatable), e.g. "
                      "rollout_loop=host")
  p.add_argument("--top", type=int, default=25)
  p.add_argument("--steps", type=int, default=20,
                 help="time this many calls of the compiled step (0: none)")
  p.add_argument("--json", default=None, help="append the rows to this JSON-lines file")
  args = p.parse_args(argv)
  if args.num_envs < 1:
    p.error("--num-envs must be at least 1")

  import jax
  import jax.numpy as jnp
  jax.config.update("jax_enable_compilation_cache", False)
  from train.envs import biped

  import robots  # pylint: disable=g-import-not-at-top
  try:
    env = biped.BipedEnv(args.robot)
  except (robots.RobotError, ValueError) as e:
    p.error(str(e).splitlines()[0])
  if args.training:  # checked before anything is traced
    from train import config as config_lib  # pylint: disable=g-import-not-at-top
    from train import run as run_lib  # pylint: disable=g-import-not-at-top
    try:
      cfg = run_lib.default_config(args.robot, "bor",
                                   {"num_envs": args.num_envs, **run_lib.overrides_of(args)})
    except config_lib.ConfigError as e:
      p.error(f"--training: {str(e).splitlines()[0]}")
  print(f"{jax.devices()[0].device_kind}, {args.robot}, {args.num_envs} envs, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}")
  keys = jax.random.split(jax.random.PRNGKey(0), args.num_envs)
  reset = jax.jit(jax.vmap(env.reset)).lower(keys)
  state = jax.eval_shape(jax.vmap(env.reset), keys)
  action = jax.ShapeDtypeStruct((args.num_envs, env.action_size), jnp.float32)
  programs = [("reset", reset), ("step", jax.jit(jax.vmap(env.step)).lower(state, action))]
  if args.parts:
    hold = jax.numpy.int32(2)

    def physics(s):
      return env.physics(env.true_physics_model(s.info["model_params"]), s.data, hold)

    def dynamics(s):
      d = s.data
      return env.dynamics_pair(s.info["model_params"], d, d.qpos, d.qvel, d.qpos, d.qvel)

    dyn_true, dyn_base = jax.eval_shape(jax.vmap(dynamics), state)

    def plan(s, dyn):
      return env.walker.plan(s.info["planner"], dyn, s.info["command"], s.info["time"])

    _, refs = jax.eval_shape(jax.vmap(plan), state, dyn_true)
    qp = lambda dyn, refs: env.tick.controller(dyn, refs, None)
    programs += [("physics", jax.jit(jax.vmap(physics)).lower(state)),
                 ("dynamics_pair", jax.jit(jax.vmap(dynamics)).lower(state)),
                 ("planner", jax.jit(jax.vmap(plan)).lower(state, dyn_true)),
                 ("wbc_qp", jax.jit(jax.vmap(qp)).lower(dyn_base, refs))]
  if args.training:
    from train import envs  # pylint: disable=g-import-not-at-top
    from train import ppo as ppo_lib  # pylint: disable=g-import-not-at-top
    ppo = ppo_lib.make_ppo(envs.make(cfg.robot, cfg.env, residual=cfg.residual), cfg)
    ts = jax.eval_shape(ppo.init, jax.random.PRNGKey(0))
    rs = jax.eval_shape(ppo.reset, jax.random.PRNGKey(1))
    # The trainer's own jitted halves, lowered as they are (with `--set rollout_loop=host`,
    # the rollout's one-step program and its stacking program).
    out = jax.eval_shape(ppo.rollout_step, ts, rs)
    host = ppo.host_rollout
    if host is None:
      programs.append(("rollout_step", ppo.rollout_step.lower(ts, rs)))
    else:
      act_args = host.act_args(ts, rs, jax.ShapeDtypeStruct((), jnp.int32))
      _, transition, stats = jax.eval_shape(host.act, *act_args)
      steps = host.unroll_length
      programs += [("rollout_act", host.donating_act().lower(*act_args)),
                   ("rollout_finish", jax.jit(host.finish).lower(*host.finish_args(
                       rs, (transition,) * steps, (stats,) * steps)))]
    programs.append(("update_step", ppo.update_step.lower(ts, out[0], out[2])))
  rows, compiled = [], {}
  for name, lowered in programs:
    row, compiled[name] = profile_compile(name, lowered, args.top)
    rows.append(row)
  if args.steps > 0:
    state = compiled["reset"](keys)
    sec = time_steps(compiled["step"], state, jnp.zeros(action.shape, action.dtype), args.steps)
    rows[1]["step_ms"] = round(sec * 1e3, 3)
    rows[1]["env_steps_per_s"] = round(args.num_envs / sec)
    print(f"\nstep: {sec * 1e3:.2f} ms per call, {args.num_envs / sec:,.0f} env steps/s "
          f"(zero action, {args.steps} calls)")
  if args.json:
    with open(args.json, "a") as f:
      for r in rows:
        f.write(json.dumps({"device": jax.devices()[0].device_kind, "robot": args.robot,
                            "num_envs": args.num_envs,
                            "xla_flags": os.environ.get("XLA_FLAGS", ""), **r}) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
