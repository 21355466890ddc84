"""Training defaults per env and per JAX backend (as MuJoCo Playground's `locomotion_params`).

`ppo_defaults(robot, backend)` gives the `PPOConfig` overrides that `train.run` applies under the
user's own flags: the env's settings, then those of the backend (`jax.default_backend()`): a CPU
trains a handful of envs, for tests and a first look; a GPU trains thousands, with the rollout,
minibatches, epochs and step size chosen for that batch (docs/results.md, "Training throughput").
"""

from __future__ import annotations

from typing import Any, Dict

from train import envs

# The bipeds: 10 s episodes (2000 control steps), rewards of Table III (up to ~31 per step)
# scaled so that the critic's targets stay O(10), and a residual that starts small
# (std = e^-3.5 ≈ 3% of each torque limit) so that early exploration does not topple the base.
# The std is capped at 5% of each torque limit: the NLL of eq. 8 sets it to the RMS error of the
# mean, and early on, with falls in the data, that would mean exploring with O(10%) of the limits
# on every joint, which topples the robot. Evaluations (`--set num_evals=N`) follow the paper's
# protocol: 128 episodes of 5 s (1000 steps).
BIPED = {
    "episode_length": 2000, "reward_scaling": 0.01, "network.init_log_std": -3.5,
    "network.max_log_std": -3.0, "checkpoint_every": 25, "eval_length": 1000,
    "eval_episodes": 128,
}

# Per backend. The paper trains one env with many gradient steps per sample; a CPU keeps that
# ratio with 16 epochs of 4 minibatches (64 Adam steps per rollout) on a few envs.
BIPED_BACKEND = {
    "cpu": {"num_envs": 8, "unroll_length": 32, "num_minibatches": 4,
            "num_updates_per_batch": 16, "learning_rate": 5e-4},
    "gpu": {"num_envs": 512, "unroll_length": 32, "num_minibatches": 4,
            "num_updates_per_batch": 16, "learning_rate": 5e-4},
}

def ppo_defaults(robot: str, backend: str | None = None) -> Dict[str, Any]:
  """`PPOConfig` overrides (dotted keys) for env `robot` on JAX backend `backend` ({} for an env
  without recommended settings). Every biped (a `robots` name or an MJCF path) shares one set."""
  if envs.is_biped(robot):
    out = dict(BIPED)
    out.update(BIPED_BACKEND.get(backend, BIPED_BACKEND["gpu"] if backend else {}))
    return out
  return {}
