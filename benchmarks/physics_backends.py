"""Bare physics on both MJX implementations: JAX (XLA) and MuJoCo Warp (`impl="warp"`).

    python benchmarks/physics_backends.py --robot kangaroo --batch 1024,8192 [--impl jax,warp]
        [--steps 200] [--out table.md]

For each implementation and batch, the env's physics of one control step (5 substeps of
`mjx.step`, `train.envs.biped.SUBSTEPS`) runs `--steps` control steps in one jitted scan, from the
robot's home pose (each env's joints offset by up to 0.02 rad) with the actuators holding the
home pose's gravity torque (open loop: the robot may fall), on the nominal model and on every
env's own Table I model (β = 1, the env's randomized fields: masses, inertias, joint friction and
damping, floor friction). It prints
control steps/s (the second call: steady state), the first call's time (compile included) and,
for Warp, the largest |qpos| difference from the JAX implementation after the first control step
and after the last.

Warp needs the `warp-lang` package and a CUDA GPU; without them its rows say why.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from train.envs import biped  # pylint: disable=g-import-not-at-top
from train.envs import randomize

IMPLS = ("jax", "warp")


def warp_unavailable() -> str | None:
  """Why `impl="warp"` cannot run here, or None."""
  if biped.warp_missing():
    return "warp-lang is not installed"
  if jax.default_backend() != "gpu":
    return f"MuJoCo Warp runs on a CUDA GPU; this backend is {jax.default_backend()}"
  return None


def home_torque(mj_model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
  """Actuator controls whose joint torques balance gravity at `qpos` (least squares)."""
  d = mujoco.MjData(mj_model)
  d.qpos[:] = qpos
  mujoco.mj_forward(mj_model, d)
  moment = np.zeros((mj_model.nu, mj_model.nv))
  mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr,
                          d.moment_colind)
  u, *_ = np.linalg.lstsq(moment.T, d.qfrc_bias, rcond=None)
  return u


def rollout(model, data, steps: int, model_axes):
  """`steps` control steps of `biped.SUBSTEPS` substeps for a batch of envs."""

  step = jax.vmap(mjx.step, in_axes=(model_axes, 0))

  def control_step(d, _):
    d = jax.lax.fori_loop(0, biped.SUBSTEPS, lambda i, x: step(model, x), d)
    return d, d.qpos

  return jax.lax.scan(control_step, data, None, length=steps)[1]


def run(env, impl: str, batch: int, steps: int, randomized: bool):
  """(first call s, steady control steps/s, qpos after each control step (steps, batch, nq))."""
  mj = env.mj_model
  rng = np.random.default_rng(0)
  qpos = np.tile(np.asarray(env.home_qpos), (batch, 1))
  qpos[:, 7:] += rng.uniform(-0.02, 0.02, (batch, mj.nq - 7))
  ctrl = home_torque(mj, np.asarray(env.home_qpos))
  if impl == "jax":
    model = env.mjx_model
    template = mjx.make_data(model)
  else:
    model = biped.warp_model(mj)
    template = biped.warp_data(mj, mjx.make_data(env.mjx_model), batch)
  model_axes = None
  if randomized:  # the same draws for both implementations, from the nominal JAX model
    params = jax.vmap(lambda k: randomize.sample_params(env.mjx_model, k, env.randomization))(
        jax.random.split(jax.random.PRNGKey(1), batch))
    model = randomize.apply_params(model, params)
    model_axes = randomize.model_in_axes(model)
  data = jax.vmap(lambda q: template.replace(qpos=q, ctrl=jnp.asarray(ctrl, jnp.float32)))(
      jnp.asarray(qpos, jnp.float32))
  f = jax.jit(lambda m, d: rollout(m, d, steps, model_axes))
  t0 = time.perf_counter()
  out = f(model, data)
  jax.block_until_ready(out)
  first = time.perf_counter() - t0
  t0 = time.perf_counter()
  out = f(model, data)
  jax.block_until_ready(out)
  wall = time.perf_counter() - t0
  return first, batch * steps / wall, np.asarray(out)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--robot", default="kangaroo")
  ap.add_argument("--batch", default="1024,8192")
  ap.add_argument("--impl", default="jax,warp")
  ap.add_argument("--steps", type=int, default=200)
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  try:
    batches = [int(b) for b in args.batch.split(",") if b]
  except ValueError:
    raise SystemExit(f"error: --batch takes integers, got {args.batch!r}") from None
  impls = [i for i in args.impl.split(",") if i]
  if bad := [i for i in impls if i not in IMPLS]:
    raise SystemExit(f"error: --impl takes {', '.join(IMPLS)}, got {bad}")
  if min(batches + [args.steps]) < 1:
    raise SystemExit("error: --batch and --steps must be at least 1")
  env = biped.BipedEnv(args.robot, biped.EnvConfig(beta=1.0))
  dev = jax.devices()[0]
  lines = [f"Device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}, mujoco "
           f"{mujoco.__version__}; {args.robot}, {biped.SUBSTEPS} substeps per control step, "
           f"{args.steps} control steps per call", "",
           "| implementation | model | envs | control steps/s | physics steps/s | first call s "
           "(compile) | max abs qpos vs JAX: first / last control step |", "|---|---|---|---|---|---|---|"]
  print("\n".join(lines), flush=True)
  why = warp_unavailable()
  for randomized in (False, True):
    for batch in batches:
      ref = None
      for impl in impls:
        name = "randomized (β = 1)" if randomized else "nominal"
        if impl == "warp" and why:
          lines.append(f"| warp | {name} | {batch} | - | - | - | not run: {why} |")
        else:
          try:
            first, sps, q = run(env, impl, batch, args.steps, randomized)
          except Exception as e:  # pylint: disable=broad-except  (a row that fails says why)
            lines.append(f"| {impl} | {name} | {batch} | - | - | - | failed: "
                         f"{type(e).__name__}: {str(e).splitlines()[0][:160]} |")
          else:
            if impl == "jax":
              ref = q
            diff = "-" if ref is None or impl == "jax" else (
                f"{np.abs(q[0] - ref[0]).max():.1e} / {np.abs(q[-1] - ref[-1]).max():.1e}")
            lines.append(f"| {impl} | {name} | {batch} | {sps:,.0f} | "
                         f"{sps * biped.SUBSTEPS:,.0f} | {first:.1f} | {diff} |")
        print(lines[-1], flush=True)
  if args.out:
    with open(args.out, "w") as fh:
      fh.write("\n".join(lines) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
