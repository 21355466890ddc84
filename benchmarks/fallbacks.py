"""Why the WBC's QP results are rejected: the residuals of every solve in an env rollout.

    python benchmarks/fallbacks.py [--robot bruce] [--envs 8] [--steps 150] [--beta 1.0] [--seed 0]

Runs the base policy (residual 0) of `train.envs.biped.BipedEnv` for `--steps` control steps in `--envs`
envs (MJX, this machine's backend) and records, through `jax.debug.callback`, the equality residual,
the inequality violation and the finite flag of every QP solve, base and oracle alike. The
controller rejects a solve (and falls back to joint PD with gravity compensation) when it is not
finite, when the equality residual is ≥ `WBCConfig.eq_tol` or the violation ≥ `ineq_tol`
(`wbc_jax.controller.control`). Prints the base fallback share over the steps of running episodes
(this raw env does not auto-reset, so a fallen robot's steps are left out) and how the rejected
solves split between the two tolerances, with percentiles of their residuals (from the steps
before the first episode ends).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from train.envs import biped
from wbc_jax import qp as qplib


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robot", default="bruce")
  ap.add_argument("--envs", type=int, default=8)
  ap.add_argument("--steps", type=int, default=150)
  ap.add_argument("--beta", type=float, default=1.0)
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args()

  records = []
  solve = qplib.solve

  def recording_solve(problem, iterations, solver):
    sol = solve(problem, iterations, solver)
    jax.debug.callback(lambda *a: records.append([np.ravel(np.asarray(x)) for x in a]),
                       sol.eq_residual, sol.ineq_violation, sol.finite)
    return sol

  # The controller looks `qplib.solve` up at trace time, so every solve the env jits records.
  qplib.solve = recording_solve
  env = biped.BipedEnv(args.robot, biped.EnvConfig(beta=args.beta, episode_seconds=5.0))
  cfg = env.walker.wbc_cfg
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(args.seed), args.envs))
  zeros = jnp.zeros((args.envs, env.action_size))
  share, alive, kept = [], np.ones(args.envs, bool), []
  for t in range(args.steps):
    n0 = len(records)
    state = step(state, zeros)
    # Only steps of running episodes count (this raw env does not auto-reset), and residuals
    # only from steps before the first episode ends, as the callback's rows are not per env.
    share += list(np.asarray(state.info["fallback_base"])[alive])
    if alive.all():
      kept += records[n0:]
    alive &= ~np.asarray(state.done, bool)
    if not alive.any():
      break
  eq, ineq, finite = (np.concatenate([r[k] for r in kept]) for k in range(3))
  print(f"ran {t + 1} control steps (all episodes ended or --steps); residuals of the {eq.size} "
        "solves (base and oracle) before the first episode ended")
  finite = finite.astype(bool)
  eq_bad, ineq_bad = eq >= cfg.eq_tol, ineq >= cfg.ineq_tol
  bad = eq_bad | ineq_bad | ~finite
  print(f"{args.robot}, beta {args.beta}, {args.envs} envs, up to {args.steps} control steps "
        f"({cfg.contact_model}, {cfg.iterations} iterations, eq_tol {cfg.eq_tol:g}, "
        f"ineq_tol {cfg.ineq_tol:g})")
  print(f"base fallback share: {np.mean(share):.3f}")
  print(f"solves {eq.size}, rejected {bad.sum()}: equality only {(eq_bad & ~ineq_bad).sum()}, "
        f"inequality only {(ineq_bad & ~eq_bad).sum()}, both {(eq_bad & ineq_bad).sum()}, "
        f"non-finite {(~finite).sum()}")
  if bad.any():
    for name, v in (("equality residual", eq), ("inequality violation", ineq)):
      p = np.percentile(v[bad & finite], [10, 50, 90])
      print(f"  {name} of the rejected, p10 / p50 / p90: {p[0]:.2e} / {p[1]:.2e} / {p[2]:.2e}")
    for tol in (2 * cfg.eq_tol, 5 * cfg.eq_tol, 10 * cfg.eq_tol):
      print(f"  rejected if eq_tol were {tol:g}: {((eq >= tol) | ineq_bad | ~finite).sum()}")


if __name__ == "__main__":
  main()
