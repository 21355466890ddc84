"""Soak: millions of randomized control steps, counting everything that must never happen.

    python benchmarks/soak.py [--robots kangaroo,h1_2,bruce] [--betas 1.0,1.5]
        [--policies base,oracle] [--learned kangaroo=DIR ...] [--steps 1000000] [--envs 4096]
        [--chunk 50] [--out table.md]

For each robot, β and policy, `--envs` auto-resetting envs (`train.wrappers.wrap_for_training`,
10 s episodes, Table I randomization at level β drawn per env) run `--steps` control steps in
total, in jitted chunks of `--chunk` steps. Policies: `base` (zero residual: the base controller
alone), `oracle` (the residual τ* − τ_b, i.e. the oracle's torque) and, with `--learned ROBOT=DIR`,
the mean action of an exported residual policy (`train.export`, a `train.run` folder or its
`export/`). The policies share one compiled chunk per robot (traced weights choose the action),
and so do the levels (β is traced into the reset; the auto-reset's episodes keep it).

Counted per row (shares are of control steps unless named):
  - non-finite states (the env's `nonfinite` metric: qpos or qvel not finite after the physics),
    non-finite torques (τ_b, τ*), non-finite observations (actor and critic), non-finite actions;
    all should be 0;
  - QP fallbacks, each `qp_fallback*` metric of the env (base and oracle, and by reason where the
    controller reports reasons);
  - terminations per 1,000 steps by cause: non-finite state, ‖e_ξ‖ above the limit, and a fall
    (base height below the limit), with the time limit apart;
  - device memory in use after the first chunk and at the end (`memory_stats`; n/a on a CPU).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from train import export as export_lib  # pylint: disable=g-import-not-at-top
from train import networks as networks_lib
from train import wrappers
from train.envs import biped


def _finite(tree) -> jax.Array:
  """() bool per env: every leaf of `tree` (batched, [B, ...]) is finite."""
  leaves = [jnp.reshape(jnp.isfinite(x), (x.shape[0], -1)).all(axis=1)
            for x in jax.tree.leaves(tree)]
  return jnp.stack(leaves).all(axis=0)


def make_chunk(batched, chunk: int, dcm_limit: float, policy_fn=None):
  """`(state, carry, (w_oracle, w_learned)) -> (state, carry, counts)` over `chunk` steps.

  The action is `w_oracle * (τ* − τ_b)` (0: the base controller alone, 1: the oracle's torque),
  or with `w_learned > 0` the learned mean action of `policy_fn` (`(carry, obs) -> (carry,
  action)` for one env), which then runs in every row, so that one program serves all three.
  `dcm_limit` (m) is the env's termination threshold on ‖e_ξ‖, which tells a DCM termination
  from a fall.
  """
  limit = float(dcm_limit)

  def step(c, _):
    state, carry, (w_oracle, w_learned) = c
    action = w_oracle * (state.info["oracle_torque"] - state.info["base_torque"])
    new_carry = carry
    if policy_fn is not None:
      new_carry, learned = jax.vmap(policy_fn)(carry, state.obs["state"])
      action = jnp.where(w_learned > 0, learned, action)
    bad_action = ~_finite(action)
    nxt = batched.step(state, action)
    m = nxt.metrics
    done = nxt.done > 0
    timeout = done & (nxt.info["truncation"] > 0)
    term = done & ~timeout
    nonfinite = m["nonfinite"] > 0
    counts = {
        "steps": jnp.ones_like(nxt.done),
        "nonfinite_state": nonfinite.astype(jnp.float32),
        "nonfinite_torque": (~_finite((state.info["base_torque"], state.info["oracle_torque"])))
                            .astype(jnp.float32),
        "nonfinite_obs": (~_finite(nxt.obs)).astype(jnp.float32),
        "nonfinite_action": bad_action.astype(jnp.float32),
        "term_nonfinite": (term & nonfinite).astype(jnp.float32),
        "term_dcm": (term & ~nonfinite & (m["dcm_error"] > limit)).astype(jnp.float32),
        "term_fall": (term & ~nonfinite & ~(m["dcm_error"] > limit)).astype(jnp.float32),
        "time_limit": timeout.astype(jnp.float32),
    }
    for k, v in m.items():
      if k.startswith("qp_fallback"):
        counts[k] = v
    if policy_fn is not None:  # a new episode starts its actor from a zero carry
      zero = jax.tree.map(jnp.zeros_like, new_carry)
      new_carry = jax.tree.map(
          lambda z, x: jnp.where(jnp.reshape(done, done.shape + (1,) * (x.ndim - 1)), z, x),
          zero, new_carry)
    return (nxt, new_carry, (w_oracle, w_learned)), jax.tree.map(jnp.sum, counts)

  def run(state, carry, weight):
    (state, carry, _), counts = jax.lax.scan(step, (state, carry, weight), None, length=chunk)
    return state, carry, jax.tree.map(jnp.sum, counts)

  return jax.jit(run)


def _memory() -> float:
  stats = jax.devices()[0].memory_stats() or {}
  return stats.get("bytes_in_use", float("nan")) / 2**20


def soak(robot: str, betas, policies, learned, steps: int, envs: int, chunk: int, seed=0):
  """Rows (one per policy and β) of counts over `steps` control steps at each level of `betas`.

  Every row runs one compiled program: β is traced into the reset (`BipedEnv.reset(rng,
  beta)`; the auto-reset's episodes keep it) and weights choose the acting policy. With a
  learned policy for `robot`, its forward pass also runs (unused) in the base and oracle rows.
  """
  config = biped.EnvConfig(beta=max(betas))
  env = biped.BipedEnv(robot, config, residual=True)
  batched = wrappers.wrap_for_training(env, config.episode_length)
  n_chunks = max(1, math.ceil(steps / (envs * chunk)))
  todo = list(policies) + (["learned"] if robot in learned else [])
  policy_fn, carry0 = None, jnp.zeros((envs,))
  if robot in learned:
    path = learned[robot]
    exported = export_lib.load_exported(export_lib.find_export(path))
    if exported.config.get("robot") not in (None, robot):
      raise SystemExit(f"error: {path} holds a policy of {exported.config['robot']!r}, "
                       f"not {robot!r}")
    if not exported.config.get("residual", True):
      raise SystemExit(f"error: {path} holds a direct-torque policy; the soak runs residual ones")
    policy_fn, one = exported.policy_fn, exported.init_carry()
    carry0 = jax.tree.map(lambda x: jnp.broadcast_to(x, (envs,) + x.shape), one)
  run = make_chunk(batched, chunk, config.dcm_termination, policy_fn)
  reset = jax.jit(batched.reset)  # jitted, so that its outputs key the chunk's compile as the
                                  # chunk's own outputs do
  for name in todo:
    weight = (jnp.float32(name == "oracle"), jnp.float32(name == "learned"))
    for beta in betas:
      carry = carry0
      state = reset(jax.random.split(jax.random.PRNGKey(seed), envs), jnp.float32(beta))
      t0 = time.perf_counter()
      state, carry, counts = run(state, carry, weight)
      total = jax.device_get(counts)
      compile_s = time.perf_counter() - t0
      mem0 = _memory()
      t1 = time.perf_counter()
      for _ in range(n_chunks - 1):
        state, carry, counts = run(state, carry, weight)
        total = jax.tree.map(lambda a, b: a + b, total, jax.device_get(counts))
      wall = time.perf_counter() - t1
      mem1 = _memory()
      total = {k: float(v) for k, v in total.items()}
      n = total["steps"]
      row = {**total, "robot": robot, "beta": beta, "policy": name, "envs": envs,
             "steps": int(n), "compile_s": compile_s,
             "steps_per_s": (n - envs * chunk) / wall if n_chunks > 1 else float("nan"),
             "mem_start_mib": mem0, "mem_end_mib": mem1}
      print(_row(row), flush=True)
      yield row


def _mib(v: float) -> str:
  """MiB in use, or "-" where the backend reports none (a CPU)."""
  return "-" if math.isnan(v) else f"{v:.0f}"


def _row(r) -> str:
  n = r["steps"]
  fallbacks = " ".join(f"{k[len('qp_fallback_'):]} {100 * v / n:.3f}%"
                       for k, v in sorted(r.items()) if k.startswith("qp_fallback"))
  per_k = lambda k: 1000 * r[k] / n
  return (f"| {r['robot']} | {r['beta']:.1f} | {r['policy']} | {n:,} | "
          f"{int(r['nonfinite_state'])} / {int(r['nonfinite_torque'])} / "
          f"{int(r['nonfinite_obs'])} / {int(r['nonfinite_action'])} | {fallbacks} | "
          f"{per_k('term_dcm'):.2f} / {per_k('term_fall'):.2f} / {per_k('term_nonfinite'):.2f} "
          f"| {per_k('time_limit'):.2f} | {_mib(r['mem_start_mib'])} → {_mib(r['mem_end_mib'])} | "
          f"{r['steps_per_s']:,.0f} |")


HEADER = ("| robot | β | policy | control steps | non-finite state / τ / obs / action | "
          "QP fallbacks (share of steps) | terminations per 1k steps: DCM / fall / non-finite | "
          "time limits per 1k | device MiB start → end | steps/s |\n"
          "|---|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--robots", default="kangaroo,h1_2,bruce")
  ap.add_argument("--betas", default="1.0,1.5")
  ap.add_argument("--policies", default="base,oracle")
  ap.add_argument("--learned", action="append", default=[], metavar="ROBOT=DIR",
                  help="an exported residual policy of ROBOT to soak too")
  ap.add_argument("--steps", type=int, default=1_000_000)
  ap.add_argument("--envs", type=int, default=4096)
  ap.add_argument("--chunk", type=int, default=50)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--out", help="also write the table here")
  args = ap.parse_args(argv)
  robots = [r for r in args.robots.split(",") if r]
  policies = [p for p in args.policies.split(",") if p]
  if bad := [p for p in policies if p not in ("base", "oracle")]:
    raise SystemExit(f"error: --policies takes base and oracle (a learned one via --learned), "
                     f"got {bad}")
  learned = {}
  for item in args.learned:
    robot, sep, path = item.partition("=")
    if not sep or not os.path.isdir(path):
      raise SystemExit(f"error: --learned expects ROBOT=DIR of an export, got {item!r}")
    learned[robot] = path
  try:
    betas = [float(b) for b in args.betas.split(",") if b]
    for b in betas:
      biped.EnvConfig(beta=b)
  except ValueError as e:
    raise SystemExit(f"error: --betas: {e}") from None
  if min(args.steps, args.envs, args.chunk) < 1:
    raise SystemExit("error: --steps, --envs and --chunk must be at least 1")
  print(f"Device: {jax.devices()[0].device_kind} · {args.envs} envs · chunks of {args.chunk}")
  print(HEADER)
  rows = []
  for robot in robots:
    for row in soak(robot, betas, policies, learned, args.steps, args.envs, args.chunk, args.seed):
      rows.append(row)
      if args.out:  # after every row, so that a run cut short keeps what it measured
        with open(args.out, "w") as f:
          f.write(f"Device: {jax.devices()[0].device_kind} · {args.envs} envs\n\n{HEADER}\n")
          f.write("\n".join(_row(r) for r in rows) + "\n")
        with open(os.path.splitext(args.out)[0] + ".jsonl", "w") as f:
          f.writelines(json.dumps(r) + "\n" for r in rows)
  return 0


if __name__ == "__main__":
  sys.exit(main())
