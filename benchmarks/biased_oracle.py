"""Does the RL term of eq. 9 act? IL against BOR on a point mass whose oracle is biased.

    python benchmarks/biased_oracle.py [--seeds 0 1 2] [--updates 60] [--oracle-bias 1.0] \
        [--out table.md]

The point mass's oracle adds a constant torque `oracle_bias` (N), so it holds the mass
`oracle_bias / (m kp)` off the origin, where the reward exp(-2 |x|) peaks; the env gives no
torque-tracking reward. Imitation (IL) can only copy the oracle: doing better than it takes the RL
term. Each row trains one configuration for `--updates` updates per seed (16 envs x 8 steps, tiny
networks) and scores the deterministic policy on 64 fixed episodes of 50 steps: the return and the
mean |x| over their second half (the oracle's own offset is 0.25 m at the default bias), beside
the PPO steps' clip fraction and KL over the second half of training (mean ± std over seeds).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

TINY = {"network.lstm_sizes": (16, 16), "network.policy_hidden_sizes": (32,),
        "network.value_hidden_sizes": (32, 32)}
# (name, method, overrides)
CONFIGS = (
    ("IL", "il", {}),
    ("BOR, joint loss (eq. 9)", "bor", {"supervision": "joint"}),
    ("BOR, joint loss, adaptive step", "bor",
     {"supervision": "joint", "learning_rate_schedule": "adaptive"}),
    ("BOR, phased, fixed step", "bor", {"supervision": "phased"}),
    ("BOR, phased, adaptive PPO step", "bor",
     {"supervision": "phased", "learning_rate_schedule": "adaptive"}),
    ("ResRL", "resrl", {}),
)


def score(result, env, num_envs: int = 64, steps: int = 50):
  """(return, mean |x| over the second half) of the mean action on fixed episodes."""
  import jax
  import jax.numpy as jnp
  from train import networks as networks_lib
  from train import trainer
  policy = jax.jit(trainer.make_policy(result.ppo, result.training_state))
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(123), num_envs))
  carry = networks_lib.init_carry(result.ppo.networks.config, (num_envs,))
  ret, errors = 0.0, []
  for t in range(steps):
    carry, mean = policy(carry, state.obs)
    state = step(state, mean)
    ret = ret + state.reward
    if t >= steps // 2:
      errors.append(state.metrics["position_error"])
  return float(jnp.mean(ret)), float(jnp.mean(jnp.stack(errors)))


def train_one(method, overrides, seed, updates, oracle_bias):
  from train import ppo as ppo_lib
  from train import trainer
  from train.envs.point_mass import PointMassConfig, PointMassOracle
  env = PointMassOracle(PointMassConfig(oracle_bias=oracle_bias, torque_reward=False),
                        residual=True)
  common = dict(num_envs=16, unroll_length=8, num_minibatches=2, num_updates_per_batch=4,
                episode_length=50, num_timesteps=16 * 8 * updates, learning_rate=1e-3,
                seed=seed, **TINY)
  cfg = ppo_lib.make_config(method, **{**common, **overrides})
  result = trainer.train(env, cfg)
  rows = result.metrics[len(result.metrics) // 2:]
  mean = lambda k: float(np.mean([r[k] for r in rows])) if k in rows[0] else float("nan")
  ret, err = score(result, env)
  return {"return": ret, "error": err, "clip": mean("policy/clip_fraction"),
          "kl": mean("policy/kl")}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
  p.add_argument("--updates", type=int, default=60)
  p.add_argument("--oracle-bias", type=float, default=1.0)
  p.add_argument("--out", default=None)
  args = p.parse_args(argv)
  if args.updates < 2:
    raise SystemExit(f"biased_oracle.py: --updates must be >= 2, got {args.updates}")
  lines = [f"point mass, oracle bias {args.oracle_bias:g} N, {args.updates} updates of 16 envs x "
           f"8 steps, seeds {' '.join(map(str, args.seeds))}", "",
           "| configuration | return (of 50 steps) | mean abs x, second half (m) | PPO clip fraction "
           "| PPO KL |", "|---|---|---|---|---|"]
  for name, method, overrides in CONFIGS:
    t0 = time.perf_counter()
    runs = [train_one(method, overrides, s, args.updates, args.oracle_bias) for s in args.seeds]
    cell = lambda k, fmt: (f"{np.mean([r[k] for r in runs]):{fmt}} ± "
                           f"{np.std([r[k] for r in runs]):{fmt}}")
    lines.append(f"| {name} | {cell('return', '.2f')} | {cell('error', '.3f')} | "
                 f"{cell('clip', '.2f')} | {cell('kl', '.4f')} |")
    print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
  table = "\n".join(lines)
  print(table)
  if args.out:
    with open(args.out, "w") as fh:
      fh.write(table + "\n")


if __name__ == "__main__":
  main()
