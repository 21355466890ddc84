"""Why the WBC's QP results are rejected: fallback shares by reason, and residuals against float64.

    python benchmarks/fallbacks.py [--robot bruce|kangaroo|h1_2|all] [--policy base,oracle]
        [--envs 16] [--steps 300] [--beta 1.0] [--seed 0] [--reference 300] [--wbc k=v,...]
        [--save qps.npz]

For each robot and acting policy (`base`: zero residual, the base controller alone; `oracle`: the
residual τ* − τ_b, i.e. the oracle's torque), `--envs` auto-resetting envs
(`train.wrappers.wrap_for_training`: 10 s episodes, Table I at level β) run `--steps` control
steps each on this machine's backend. Every step solves two QPs: the base controller's (nominal
model, noisy and delayed state) and the oracle's (true model and state). The controller rejects a
result, and falls back to joint PD with gravity compensation, for the reasons of
`wbc_jax.controller.rejection` (non-finite, equality residual ≥ `eq_tol`, inequality violation ≥
`ineq_tol`, complementarity ≥ `gap_tol`); the table gives, from the env's `qp_fallback_*`
metrics, the share of control steps whose base or oracle QP fell back, in all and per reason (a
solve can miss several tolerances).

With `--reference K` (default 300; 0 skips it) every solve is also recorded through
`jax.debug.callback`, and up to K rejected and K accepted float32 QPs are solved again in float64
(`wbc_jax.dense_ip`, 60 iterations): the second table compares their float32 and float64
residuals and gives the float32 torques' error |τ32 − τ64|∞ / |τ64|∞ against float64. A QP that
float64 solves to rounding but float32 does not is a float32 failure, not an infeasible QP.
`--save` writes the recorded QPs and their float32 solutions to an .npz (keys
`{robot}_{base,oracle}_{rejected,accepted}_{Q,q,A,b,G,h,x}`).
"""

import argparse
import contextlib
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import robots  # pylint: disable=g-import-not-at-top
from train import wrappers
from train.envs import biped
from train.envs import tick as tick_lib
from wbc_jax import controller
from wbc_jax import dense_ip
from wbc_jax import qp as qplib

REFERENCE_ITERATIONS = 60  # float64: converged on every QP measured


class Recorder:
  """Keeps QPs of `qplib.solve` calls made while tracing the env: all rejected ones, up to
  `limit`, and up to `limit` accepted ones (every `stride`-th), per QP kind (base, oracle)."""

  def __init__(self, cfg: controller.WBCConfig, limit: int, stride: int = 50):
    self.cfg, self.limit, self.stride = cfg, limit, stride
    self.kept = {(who, bad): [] for who in ("base", "oracle") for bad in (False, True)}
    self.seen = 0
    self.kind = "base"

  @contextlib.contextmanager
  def tagging(self):
    """Patches the tick's controller call so that the solves it traces know their kind."""
    original = tick_lib.Tick.controller

    def tagged(tick, dyn, refs, mu=None):
      self.kind = "base" if mu is None else "oracle"  # the tick passes μ to the oracle only
      return original(tick, dyn, refs, mu)

    solve = qplib.solve

    def recording(problem, iterations, solver="auto"):
      sol = solve(problem, iterations, solver)
      jax.debug.callback(self._record(self.kind), *problem, *sol)
      return sol

    tick_lib.Tick.controller, qplib.solve = tagged, recording
    try:
      yield self
    finally:
      tick_lib.Tick.controller, qplib.solve = original, solve

  def _record(self, kind):
    def record(*arrays):
      arrays = [np.asarray(a) for a in arrays]
      if arrays[6].ndim == 1:  # one solve per call (else a batch of them)
        arrays = [a[None] for a in arrays]
      for i in range(arrays[6].shape[0]):
        Q, q, A, b, G, h, x, eq, ineq, finite, gap = (a[i] for a in arrays)
        bad = not (finite and eq < self.cfg.eq_tol and ineq < self.cfg.ineq_tol
                   and gap < self.cfg.gap_tol)
        self.seen += 1
        keep = self.kept[(kind, bad)]
        if len(keep) < self.limit and (bad or self.seen % self.stride == 0):
          keep.append(dict(Q=Q, q=q, A=A, b=b, G=G, h=h, x=x, eq=eq, ineq=ineq, gap=gap))
    return record


def rollout(robot: str, policies, args, recorder=None):
  """{policy: sums of the env's `qp_fallback_*` metrics over `args.steps` steps of `args.envs`
  envs}, and the env. The policies share one compiled rollout (the residual's weight is traced)."""
  config = biped.EnvConfig(beta=args.beta, wbc_overrides=biped.parse_wbc_overrides(args.wbc))
  env = biped.BipedEnv(robot, config, residual=True)
  batched = wrappers.wrap_for_training(env, config.episode_length)

  def run(state, weight):
    def step(state, _):
      action = weight * (state.info["oracle_torque"] - state.info["base_torque"])
      state = batched.step(state, action)
      return state, {k: v for k, v in state.metrics.items() if k.startswith("qp_fallback")}
    return jax.lax.scan(step, state, None, length=args.steps)[1]

  reset, run = jax.jit(batched.reset), jax.jit(run)
  out = {}
  with recorder.tagging() if recorder else contextlib.nullcontext():
    for policy in policies:
      state = reset(jax.random.split(jax.random.PRNGKey(args.seed), args.envs))
      metrics = jax.device_get(run(state, jnp.float32(policy == "oracle")))
      out[policy] = {k: float(np.sum(v)) for k, v in metrics.items()}
  return out, env


def _torques(G, h, x, tau_max, nu):
  """τ (B, nu) of solutions x: `build_qp` stacks the rows ±τ/τ_max ≤ 1 last."""
  T = G[:, -2 * nu:-nu]
  return tau_max * (np.einsum("bij,bj->bi", T, x) + 0.5 * (h[:, -nu:] - h[:, -2 * nu:-nu]))


def reference_rows(robot: str, recorder: Recorder, nu: int):
  """Rows of the float64 comparison, one per (QP kind, rejected or accepted) with QPs kept."""
  tau_max = np.asarray(recorder.cfg.torque_limits)
  pct = lambda v, q: f"{np.percentile(v[np.isfinite(v)], q):.1e}" if np.isfinite(v).any() else "-"
  rows = []
  for (kind, bad), kept in sorted(recorder.kept.items()):
    if not kept:
      continue
    batch = [np.stack([k[n] for k in kept]).astype(np.float64) for n in "Q q A b G h".split()]
    with jax.enable_x64(True):
      solve = jax.jit(jax.vmap(lambda *a: dense_ip.solve(*a, REFERENCE_ITERATIONS).x))
      x64 = np.asarray(solve(*[jnp.asarray(a) for a in batch]))
    Q, q, A, b, G, h = batch
    x32 = np.stack([k["x"] for k in kept]).astype(np.float64)
    eq64 = np.abs(np.einsum("bij,bj->bi", A, x64) - b).max(axis=1)
    ineq64 = np.maximum(np.einsum("bij,bj->bi", G, x64) - h, 0.0).max(axis=1)
    t32, t64 = _torques(G, h, x32, tau_max, nu), _torques(G, h, x64, tau_max, nu)
    err = np.abs(t32 - t64).max(axis=1) / np.maximum(np.abs(t64).max(axis=1), 1e-9)
    err = np.where(np.isfinite(err), err, np.inf)
    eq32 = np.array([float(k["eq"]) for k in kept])
    ineq32 = np.array([float(k["ineq"]) for k in kept])
    rows.append(f"| {robot} | {kind} | {'rejected' if bad else 'accepted'} | {len(kept)} | "
                f"{int(np.sum(~np.isfinite(x32).all(axis=1)))} | "
                f"{pct(eq32, 50)} / {pct(eq32, 100)} | {eq64.max():.1e} | "
                f"{pct(ineq32, 50)} / {pct(ineq32, 100)} | {ineq64.max():.1e} | "
                f"{pct(err, 50)} / {pct(err, 90)} / {pct(err, 100)} |")
  return rows


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--robot", default="bruce", help="a robot's name, or all (kangaroo,h1_2,bruce)")
  ap.add_argument("--policy", default="base,oracle", help="acting policies: base, oracle")
  ap.add_argument("--envs", type=int, default=16)
  ap.add_argument("--steps", type=int, default=300)
  ap.add_argument("--beta", type=float, default=1.0)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--reference", type=int, default=300,
                  help="rejected and accepted QPs (each, per QP kind) solved again in float64")
  ap.add_argument("--wbc", default="", help="WBC overrides name=value,... (e.g. eq_tol=2e-3)")
  ap.add_argument("--save", default=None, help="write the recorded QPs to this .npz")
  args = ap.parse_args()
  names = ["kangaroo", "h1_2", "bruce"] if args.robot == "all" else args.robot.split(",")
  for name in names:
    if name not in robots.names():
      ap.error(f"unknown robot {name!r}; expected one of {robots.names()} or all")
  policies = args.policy.split(",")
  reasons = controller.REJECTION_REASONS
  table = ["| robot | acting policy | QP | control steps | fallbacks | fallback % | "
           + " | ".join(f"{r} %" for r in reasons) + " |",
           "|---|---|---|---|---|---|" + "---|" * len(reasons)]
  ref_table = ["| robot | QP | float32 result | QPs | non-finite | float32 eq residual p50 / max | "
               "float64 max | float32 ineq violation p50 / max | float64 max | torque error vs "
               "float64 p50 / p90 / max (finite) |", "|---|---|---|---|---|---|---|---|---|---|"]
  saved = {}
  for name in names:
    recorder = None
    if args.reference:
      config = biped.EnvConfig(beta=args.beta, wbc_overrides=biped.parse_wbc_overrides(args.wbc))
      recorder = Recorder(biped.BipedEnv(name, config).walker.wbc_cfg, args.reference)
    results, env = rollout(name, policies, args, recorder)
    n = args.envs * args.steps
    for policy in policies:
      sums = results[policy]
      share = lambda k: f"{100 * sums[k] / n:.2f}"
      for who in ("base", "oracle"):
        total = sums[f"qp_fallback_{who}"]
        table.append(f"| {name} | {policy} | {who} | {n:,} | {int(total)} | "
                     f"{share(f'qp_fallback_{who}')} | "
                     + " | ".join(share(f"qp_fallback_{who}_{r}") for r in reasons) + " |")
        print(table[-1], flush=True)
    cfg = env.walker.wbc_cfg
    print(f"{name}: {cfg.contact_model}, {cfg.iterations} iterations, eq_tol {cfg.eq_tol:g}, "
          f"ineq_tol {cfg.ineq_tol:g}, gap_tol {cfg.gap_tol:g}, beta {args.beta:g}", flush=True)
    if recorder is not None:
      ref_table += reference_rows(name, recorder, env.action_size)
      for (kind, bad), kept in recorder.kept.items():
        for key in ("Q", "q", "A", "b", "G", "h", "x") if kept else ():
          saved[f"{name}_{kind}_{'rejected' if bad else 'accepted'}_{key}"] = np.stack(
              [k[key] for k in kept])
  print("\n".join(["", *table]))
  if args.reference:
    print("\n".join(["", "Recorded QPs (both acting policies) solved again in float64:", "",
                     *ref_table]))
  if args.save:
    np.savez_compressed(args.save, **saved)


if __name__ == "__main__":
  main()
