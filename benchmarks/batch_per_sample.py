"""Sample efficiency of PPO batch settings on the point-mass task, whose oracle is known.

    python benchmarks/batch_per_sample.py [--samples 262144,524288] [--config NAME:key=value,...]

Each configuration trains BOR on `point_mass_oracle` (tiny networks, 50-step episodes) to each
sample count, then scores the mean |policy − (τ* − τ_b)| along oracle-driven trajectories (the
residual's error against its known target, N). Default configurations: the 512-env batch that the
Kangaroo learning results use and large-batch candidates for a GPU (`train.params`). Prints a
table: configuration, updates, Adam steps (every phase of an update), error at each sample count.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from train import config as config_lib  # pylint: disable=g-import-not-at-top
from train import envs
from train import networks as networks_lib
from train import ppo as ppo_lib
from train import trainer

TINY = {"network.lstm_sizes": (16, 16), "network.policy_hidden_sizes": (32,),
        "network.value_hidden_sizes": (32, 32)}
CONFIGS = {
    "512 envs, T32, 4 mb x 16 ep, lr 5e-4": "num_envs=512,unroll_length=32,num_minibatches=4,"
                                           "num_updates_per_batch=16,learning_rate=5e-4",
    "8192 envs, T16, 16 mb x 8 ep, lr 5e-4": "num_envs=8192,unroll_length=16,num_minibatches=16,"
                                             "num_updates_per_batch=8,learning_rate=5e-4",
    "8192 envs, T16, 32 mb x 16 ep, lr 5e-4": "num_envs=8192,unroll_length=16,"
                                              "num_minibatches=32,num_updates_per_batch=16,"
                                              "learning_rate=5e-4",
    "4096 envs, T16, 16 mb x 16 ep, lr 1e-3": "num_envs=4096,unroll_length=16,"
                                              "num_minibatches=16,num_updates_per_batch=16,"
                                              "learning_rate=1e-3",
}


def oracle_error(result, env, num_envs=32, steps=20) -> float:
  """Mean |policy mean − (τ* − τ_b)| along oracle-driven trajectories (N)."""
  policy = jax.jit(trainer.make_policy(result.ppo, result.training_state))
  reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(123), num_envs))
  carry = networks_lib.init_carry(result.ppo.networks.config, (num_envs,))
  errors = []
  for _ in range(steps):
    target = ppo_lib.sup_target(state.info, residual=True)
    carry, mean = policy(carry, state.obs)
    errors.append(jnp.mean(jnp.abs(mean - target)))
    state = step(state, target)
  return float(jnp.mean(jnp.stack(errors)))


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--samples", default="262144,524288")
  ap.add_argument("--config", action="append", default=[], metavar="NAME:key=value,...")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args()
  configs = dict(c.partition(":")[::2] for c in args.config) if args.config else CONFIGS
  samples = [int(s) for s in args.samples.split(",")]
  env = envs.make("point_mass_oracle", residual=True)
  print("| configuration | " + " | ".join(f"updates / Adam steps / error at {s:,}"
                                           for s in samples) + " |")
  print("|---|" + "---|" * len(samples))
  for name, sets in configs.items():
    overrides = dict(kv.split("=", 1) for kv in sets.split(",") if kv)
    cells = []
    for n in samples:
      cfg = ppo_lib.make_config("bor", episode_length=50, num_timesteps=n, seed=args.seed,
                                **TINY)
      cfg = config_lib.override(cfg, overrides)
      t0 = time.perf_counter()
      result = trainer.train(env, cfg)
      updates = len(result.metrics)
      steps = updates * cfg.num_minibatches * sum(epochs for _, epochs in cfg.phases)
      cells.append(f"{updates} / {steps} / {oracle_error(result, env):.3f} N "
                   f"({time.perf_counter() - t0:.0f} s)")
    print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
  main()
