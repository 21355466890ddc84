"""What the randomized model costs MJX physics: 5 substeps of `mjx.step`, per field of Table I.

    python benchmarks/physics_randomization.py --robot h1_2 --batch 64 [--repeats 10] [--out t.md]

The env steps each env's randomized model, the bare-physics reference of `benchmarks/env.py` the
nominal one. This times, on the same states (just after reset), the nominal model; the nominal
values passed as a batched model (the cost of batching alone); all randomized fields; the masses
and inertias alone; the floor friction alone; and the floor friction scaled uniformly (every env
alike) by 0.5, 0.8 and 1.1; and the nominal and randomized models with the solver's early stop
off (every env runs all `opt.iterations`). Differences come from the constraint solver's
iterations: a `while_loop` under `vmap` runs until the slowest env converges (MuJoCo's Newton
solver, up to `opt.iterations`, stops early on `opt.tolerance`).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from env import physics, timed  # benchmarks/env.py: 5 substeps of MJX physics; the timer
from train.envs import biped
from train.envs import randomize


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robot", default="h1_2")
  ap.add_argument("--batch", type=int, default=64)
  ap.add_argument("--repeats", type=int, default=10)
  ap.add_argument("--out")
  args = ap.parse_args()
  env = biped.BipedEnv(args.robot, biped.EnvConfig(beta=1.0))
  b = args.batch
  state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), b))
  params = state.info["model_params"]
  nom = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + x.shape),
                     randomize.nominal_params(env.mjx_model))

  def with_fields(names):
    def f(p, d):
      return physics(env.mjx_model.replace(**{n: getattr(p, n) for n in names}), d)
    return jax.jit(jax.vmap(f))

  fields = list(randomize.ModelParams._fields)
  scaled = lambda s: nom._replace(pair_friction=nom.pair_friction.at[:, :, :2].multiply(s))
  cases = [("nominal model (bare physics)", jax.jit(jax.vmap(lambda d: physics(env.mjx_model, d))),
            (state.data,)),
           ("nominal values, batched", with_fields(fields), (nom, state.data)),
           ("all randomized fields (the env)", with_fields(fields), (params, state.data)),
           ("masses and inertias only", with_fields(["body_mass", "body_inertia"]),
            (params, state.data)),
           ("floor friction only", with_fields(["pair_friction"]), (params, state.data))]
  cases += [(f"floor friction x{s} in every env", with_fields(["pair_friction"]),
             (scaled(s), state.data)) for s in (0.5, 0.8, 1.1)]
  # With opt.tolerance = 0 every env runs all opt.iterations: then the values should not matter.
  fixed = env.mjx_model.replace(opt=env.mjx_model.opt.replace(tolerance=0.0))
  cases += [("fixed iterations (tolerance 0): nominal",
             jax.jit(jax.vmap(lambda d: physics(fixed, d))), (state.data,)),
            ("fixed iterations (tolerance 0): all randomized",
             jax.jit(jax.vmap(lambda p, d: physics(randomize.apply_params(fixed, p), d))),
             (params, state.data))]
  dev = jax.devices()[0]
  lines = [f"Device: {dev.device_kind} ({dev.platform}); jax {jax.__version__}; {args.robot}, "
           f"{b} envs, 5 substeps; solver iterations <= {env.mj_model.opt.iterations}", "",
           "| model | ms | vs nominal |", "|---|---|---|"]
  base = None
  for name, f, a in cases:
    ms = 1e3 * timed(f, *a, repeats=args.repeats)[1]
    base = base or ms
    lines.append(f"| {name} | {ms:.1f} | {ms / base:.2f}x |")
    print(lines[-1], flush=True)
  text = "\n".join(lines)
  print(text)
  if args.out:
    with open(args.out, "w") as fh:
      fh.write(text + "\n")


if __name__ == "__main__":
  main()
