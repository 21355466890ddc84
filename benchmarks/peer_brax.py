"""Peer check: our PPO (MLP actor, w_sup = 0) against Brax's `ppo.train` on a Brax env.

Both get the same env, number of env steps, seeds and PPO hyperparameters, and both final policies
are scored by one evaluator (deterministic actions, `--eval-envs` episodes of up to
`--episode-length` steps on the raw Brax env). Prints a table of final returns.

  python benchmarks/peer_brax.py                   # CPU: inverted_double_pendulum, 100k steps
  python benchmarks/peer_brax.py --env ant --num-timesteps 20000000 --num-envs 2048 \
      --unroll-length 10 --num-minibatches 32 --seeds 0 1 2       # GPU

Differences that remain by design: Brax's actor is a tanh-squashed Gaussian with swish
activations; ours is a clipped Gaussian with ELU (the project's network), same layer sizes.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # pylint: disable=g-import-not-at-top
import jax.numpy as jnp
import numpy as np

if not hasattr(jax, "device_put_replicated"):
  # brax 0.14.2's ppo.train calls jax.device_put_replicated, removed in jax 0.10.
  def _device_put_replicated(x, devices):
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices))), x)
  jax.device_put_replicated = _device_put_replicated

from brax import envs as brax_envs  # pylint: disable=g-import-not-at-top
from brax.training.agents.ppo import networks as brax_ppo_networks
from brax.training.agents.ppo import train as brax_ppo

from train import ppo as ppo_lib
from train import trainer
from train.envs.brax_adapter import BraxEnv


def evaluate(env, policy, num_envs: int, episode_length: int, seed: int) -> float:
  """Mean undiscounted return of `policy(obs (B, n)) -> action (B, nu)` over num_envs episodes,
  each ending at its first `done` or after episode_length steps."""
  reset = jax.vmap(env.reset)
  step = jax.vmap(env.step)

  @jax.jit
  def run(key):
    state = reset(jax.random.split(key, num_envs))

    def f(carry, _):
      state, ret, alive = carry
      state = step(state, jnp.clip(policy(state.obs), -1.0, 1.0))
      ret = ret + alive * state.reward
      alive = alive * (1.0 - state.done)
      return (state, ret, alive), None

    (_, ret, _), _ = jax.lax.scan(f, (state, jnp.zeros(num_envs), jnp.ones(num_envs)), None,
                                  length=episode_length)
    return jnp.mean(ret)

  return float(run(jax.random.PRNGKey(10_000 + seed)))


def run_ours(args, seed: int):
  env = brax_envs.get_environment(args.env, backend=args.backend)
  cfg = ppo_lib.make_config(
      "resrl", w_sup=0.0, robot=f"brax:{args.env}", seed=seed,
      num_envs=args.num_envs, num_timesteps=args.num_timesteps,
      episode_length=args.episode_length, unroll_length=args.unroll_length,
      num_minibatches=args.num_minibatches, num_updates_per_batch=args.num_updates_per_batch,
      learning_rate=args.learning_rate, entropy_cost=args.entropy_cost,
      discounting=args.discounting, gae_lambda=0.95, clipping_epsilon=0.2,
      reward_scaling=args.reward_scaling, max_grad_norm=1.0, value_cost=0.25,
      normalize_observations=True, checkpoint_every=10**9,
      **{"network.policy": "mlp", "network.policy_hidden_sizes": (32, 32, 32, 32),
         "network.value_hidden_sizes": (256,) * 5, "network.init_log_std": 0.0})
  t0 = time.time()
  result = trainer.train(BraxEnv(env), cfg)
  seconds = time.time() - t0
  ts = result.training_state
  act = trainer.make_policy(result.ppo, ts)
  policy = lambda obs: act((), {"state": obs})[1]
  ret = evaluate(env, policy, args.eval_envs, args.episode_length, seed)
  train_return = result.metrics[-1]["episode/return"]
  return ret, train_return, seconds, int(ts.env_steps)


def run_brax(args, seed: int):
  env = brax_envs.get_environment(args.env, backend=args.backend)
  last = {}
  t0 = time.time()
  make_policy, params, _ = brax_ppo.train(
      environment=env, num_timesteps=args.num_timesteps, episode_length=args.episode_length,
      num_envs=args.num_envs, unroll_length=args.unroll_length,
      batch_size=args.num_envs // args.num_minibatches, num_minibatches=args.num_minibatches,
      num_updates_per_batch=args.num_updates_per_batch, learning_rate=args.learning_rate,
      entropy_cost=args.entropy_cost, discounting=args.discounting, gae_lambda=0.95,
      clipping_epsilon=0.2, reward_scaling=args.reward_scaling, max_grad_norm=1.0,
      normalize_observations=True, seed=seed, num_evals=2, num_eval_envs=args.eval_envs,
      use_pmap_on_reset=False,
      network_factory=functools.partial(brax_ppo_networks.make_ppo_networks,
                                        policy_hidden_layer_sizes=(32,) * 4,
                                        value_hidden_layer_sizes=(256,) * 5),
      progress_fn=lambda step, m: last.update(m, step=step))
  seconds = time.time() - t0
  inference = make_policy(params, deterministic=True)
  policy = lambda obs: inference(obs, jax.random.PRNGKey(0))[0]
  ret = evaluate(env, policy, args.eval_envs, args.episode_length, seed)
  return ret, float(last.get("eval/episode_reward", np.nan)), seconds, int(last.get("step", 0))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--env", default="inverted_double_pendulum")
  p.add_argument("--backend", default="mjx")
  p.add_argument("--num-timesteps", type=int, default=100_000)
  p.add_argument("--num-envs", type=int, default=128)
  p.add_argument("--episode-length", type=int, default=200)
  p.add_argument("--unroll-length", type=int, default=8)
  p.add_argument("--num-minibatches", type=int, default=4)
  p.add_argument("--num-updates-per-batch", type=int, default=4)
  p.add_argument("--learning-rate", type=float, default=1e-3)
  p.add_argument("--entropy-cost", type=float, default=1e-2)
  p.add_argument("--discounting", type=float, default=0.97)
  p.add_argument("--reward-scaling", type=float, default=1.0)
  p.add_argument("--eval-envs", type=int, default=32)
  p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
  args = p.parse_args(argv)

  rows = []
  for seed in args.seeds:
    for name, fn in (("ours", run_ours), ("brax", run_brax)):
      ret, own, seconds, steps = fn(args, seed)
      rows.append((name, seed, ret, own, seconds, steps))
      print(f"{name:5s} seed {seed}: eval return {ret:9.2f}  (own metric {own:9.2f})  "
            f"{steps:,} steps in {seconds:6.1f} s", flush=True)

  print(f"\n{args.env} ({args.backend}), {args.num_timesteps:,} steps, {args.num_envs} envs, "
        f"episode_length {args.episode_length}, seeds {args.seeds}")
  print("| algo | seed | eval return | own metric | steps | time (s) |")
  print("|---|---|---|---|---|---|")
  for name, seed, ret, own, seconds, steps in rows:
    print(f"| {name} | {seed} | {ret:.2f} | {own:.2f} | {steps:,} | {seconds:.1f} |")
  for name in ("ours", "brax"):
    r = np.array([row[2] for row in rows if row[0] == name])
    print(f"| {name} | mean ± std | {r.mean():.2f} ± {r.std():.2f} | | | |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
