"""Planner throughput: `mjx_dcm.step` under `jit(vmap)`, against one MJX physics step.

    python benchmarks/planner.py                                  # CPU-sized defaults
    python benchmarks/planner.py --batch 1,1024,16384 --robot h1_2 --out planner.txt

Each figure is steady state: the function is compiled and run once first (compile time is
reported apart), then timed over `--repeats` calls of a jitted `lax.scan` of `--ticks` steps, so
Python dispatch is not counted. The planner is fed the commands of 16 different random envs,
changing every 2 s, with contact events off (time-driven touchdowns).

The ratio column is planner time / physics time per batched step, both at the same batch, on
the same device. (At 200 Hz control and a 1 ms physics timestep, one control tick holds 5 physics
steps.) Measured figures: docs/results.md.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
  sys.path.insert(0, _ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import mjx_dcm  # noqa: E402
import robots  # noqa: E402

CONTROL_DT = 0.005  # s, 200 Hz


def _time(fn, *args, repeats: int):
  """(compile + first run seconds, best steady-state seconds per call, output)."""
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t0
  best = np.inf
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
  return first, best, out


def bench_planner(robot, batch: int, ticks: int, repeats: int, seed: int = 0):
  """Seconds per batched planner step (steady state) and compile seconds."""
  cfg = mjx_dcm.PlannerConfig.from_robot(robot)
  feet, yaws = mjx_dcm.standing_feet(robot)
  rng = np.random.default_rng(seed)
  limits = np.array(cfg.max_command, np.float32)
  commands = jnp.asarray(rng.uniform(-1.0, 1.0, (batch, 3)).astype(np.float32) * limits)
  init = jax.jit(jax.vmap(functools.partial(mjx_dcm.init, cfg), in_axes=(None, None, None, 0)))
  state = init(jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32), 0.0, commands)
  step = jax.vmap(functools.partial(mjx_dcm.step, cfg), in_axes=(0, 0, None, 0))
  events = jnp.zeros((batch, 2), bool)

  @jax.jit
  def run(state, commands, t0):
    def body(carry, i):
      s, t = carry
      t = t + CONTROL_DT
      # A new command every 2 s: a cheap per-env rotation of the command set.
      c = jnp.where((t % 2.0) < CONTROL_DT, jnp.roll(commands, 1, axis=0), commands)
      s, refs = step(s, c, t, events)
      return (s, t), refs.dcm[:, 0].sum()
    (state, t), out = jax.lax.scan(body, (state, t0), jnp.arange(ticks))
    return state, t, out.sum()

  t0 = jnp.float32(0.0)
  first, best, _ = _time(run, state, commands, t0, repeats=repeats)
  return best / ticks, first


def bench_physics(robot, batch: int, ticks: int, repeats: int):
  """Seconds per batched `mjx.step` (steady state) and compile seconds."""
  from wbc_jax.mjx_import import mjx  # pylint: disable=g-import-not-at-top

  model = mjx.put_model(robot.mj_model)
  data = mjx.make_data(model).replace(qpos=jnp.asarray(robot.home_qpos, jnp.float32))
  data = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), data)
  step = jax.vmap(mjx.step, in_axes=(None, 0))

  @jax.jit
  def run(data):
    def body(d, _):
      return step(model, d), None
    return jax.lax.scan(body, data, None, length=ticks)[0]

  first, best, _ = _time(run, data, repeats=repeats)
  return best / ticks, first


def main(argv=None) -> int:
  backend = jax.default_backend()
  on_cpu = backend == "cpu"
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--robot", default="h1_2")
  p.add_argument("--batch", default="1,1024,16384", help="comma-separated batch sizes")
  p.add_argument("--physics-batch", default=None,
                 help="batches at which to time mjx.step (default: all on GPU; on CPU only "
                      "1024, since MJX compiles for ~30 s per batch there); 'none' to skip")
  p.add_argument("--ticks", type=int, default=None,
                 help="planner steps per timed scan (default 200 on GPU, 50 on CPU)")
  p.add_argument("--physics-ticks", type=int, default=None,
                 help="physics steps per timed scan (default 20 on GPU, 2 on CPU)")
  p.add_argument("--repeats", type=int, default=None, help="timed calls (best is kept)")
  p.add_argument("--out", default=None, help="also write the table to this file")
  args = p.parse_args(argv)

  batches = [int(b) for b in args.batch.split(",") if b]
  if args.physics_batch is None:
    physics_batches = {1024} & set(batches) if on_cpu else set(batches)
  elif args.physics_batch.lower() == "none":
    physics_batches = set()
  else:
    physics_batches = {int(b) for b in args.physics_batch.split(",") if b}
  ticks = args.ticks or (50 if on_cpu else 200)
  physics_ticks = args.physics_ticks or (2 if on_cpu else 20)
  repeats = args.repeats or (3 if on_cpu else 5)

  robot = robots.load(args.robot)
  device = jax.devices()[0]
  header = (f"mjx_dcm planner benchmark: robot {args.robot}, backend {backend} "
            f"({device.device_kind}), jax {jax.__version__}, {platform.node()}\n"
            f"steady state over {ticks} planner / {physics_ticks} physics steps per call, best of "
            f"{repeats}; planner at {1 / CONTROL_DT:.0f} Hz, physics timestep "
            f"{robot.mj_model.opt.timestep * 1e3:g} ms")
  print(header, flush=True)
  cols = ("batch", "planner env-steps/s", "planner us/step", "compile s", "mjx.step us/step",
          "mjx compile s", "planner/mjx")
  lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  print(lines[0], flush=True)
  print(lines[1], flush=True)
  for batch in batches:
    per_step, compile_s = bench_planner(robot, batch, ticks, repeats)
    row = [f"{batch}", f"{batch / per_step:,.0f}", f"{per_step * 1e6:,.1f}", f"{compile_s:.1f}"]
    if batch in physics_batches:
      phys, phys_compile = bench_physics(robot, batch, physics_ticks, max(1, repeats - 1))
      row += [f"{phys * 1e6:,.0f}", f"{phys_compile:.1f}", f"{100 * per_step / phys:.2f} %"]
    else:
      row += ["-", "-", "-"]
    lines.append("| " + " | ".join(row) + " |")
    print(lines[-1], flush=True)
  if args.out:
    with open(args.out, "w") as f:
      f.write(header + "\n\n" + "\n".join(lines) + "\n")
    print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
