"""Training defaults per env and per JAX backend (as MuJoCo Playground's `locomotion_params`).

`ppo_defaults(robot, backend, num_envs)` gives the `PPOConfig` overrides that `train.run` applies
under the user's own flags: the env's settings, the batch of the backend (`jax.default_backend()`)
or the user's own, and the rollout, minibatches, epochs and step size chosen for that batch: a CPU
trains a handful of envs, for tests and a first look; a GPU trains thousands (docs/results.md,
"BOR at 8192 envs on one GPU").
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

# Per batch: the rollout, minibatches and epochs measured for a batch of B envs (docs/results.md,
# "BOR at 8192 envs on one GPU" and "BOR, IL and ResRL to 3 M steps"). The paper trains one env with
# many gradient steps per sample; a few envs (a CPU, or a small GPU run) keep that ratio with 16
# epochs of 4 minibatches of 32-step sequences (64 Adam steps per rollout), which reached 85%
# success after 3M steps at 512 envs. From 2048 envs on, 16-step sequences in 16 minibatches, and
# the update in two phases (`supervision="phased"`): 4 PPO epochs on w_rl L_rl at rsl_rl's adaptive
# step size (KL 0.01, from 1e-5, floor 1e-7), then 12 supervised epochs on w_sup L_sup at 5e-4.
# At 8192 envs that keeps PPO's clip fraction at 0.10-0.21 and KL near 0.01, where the joint loss
# at 8 epochs (the earlier default) kept the clip fraction at 0.96-0.99 and the KL at 7-18. The
# LSTM replay of the update's Adam steps is unrolled (`replay_unroll`): the same arithmetic, and
# the update takes 358 ms instead of 808 ms at 8 supervised epochs on one H200. The supervised
# epochs set how fast BOR learns per sample: at 8192 envs on one H200, 8 of them reached
# 70-79% success at 4.1 M steps (2 seeds, 110k training steps/s), 16 of them 92-97% (3 seeds, 93k
# steps/s, under the 100k target), and 12 of them 98, 84 and 90% at 4.1 M steps and 95% after
# 49, 53 and 68 s of training (3 seeds, 96-101k steps/s on two H200s). Evaluations and exports
# act with a Polyak average of the actor over about 5 updates (`policy_ema` 0.8), which leaves
# training as it is: at 8 supervised epochs, a seed whose last parameters scored 16.4% at 6.0 M
# steps scored 93.8% with the average (docs/results.md, "BOR at 8192 envs on one GPU").
SMALL_BATCH = {"unroll_length": 32, "num_minibatches": 4, "num_updates_per_batch": 16,
               "learning_rate": 5e-4}
LARGE_BATCH = {"unroll_length": 16, "num_minibatches": 16, "supervision": "phased",
               "num_updates_per_batch": 4, "sup_updates_per_batch": 12, "replay_unroll": 16,
               "learning_rate_schedule": "adaptive", "learning_rate": 1e-5,
               "min_learning_rate": 1e-7, "sup_learning_rate": 5e-4, "policy_ema": 0.8}
LARGE_BATCH_FROM = 2048

# Per backend, the batch: a CPU trains a handful of envs, a GPU thousands.
BIPED_NUM_ENVS = {"cpu": 8, "gpu": 8192}

# Per backend, for every env: an accelerator steps the rollout from the host (one compiled env
# step called T times, `PPOConfig.rollout_loop`), which XLA compiles faster than the scan of T
# steps: on one H200 at 8192 Kangaroo envs the first update came 66.5 s after the trainer's
# start cold and 4.5 s warm, against 98.8 s cold with the scan, at the same training throughput
# (98,352 against 96,841 steps/s). A CPU keeps the scan: there both reached the first update in
# 82-86 s cold (docs/results.md, "The rollout stepped from the host").
ACCELERATOR = {"rollout_loop": "host"}


def batch_defaults(num_envs: int) -> Dict[str, Any]:
  """The rollout, minibatch, epoch and step-size settings for a batch of `num_envs` envs."""
  return dict(LARGE_BATCH if num_envs >= LARGE_BATCH_FROM else SMALL_BATCH)


def ppo_defaults(robot: str, backend: str | None = None,
                 num_envs: Any = None) -> Dict[str, Any]:
  """`PPOConfig` overrides (dotted keys) for env `robot` on JAX backend `backend` (for an env
  without recommended settings, only the backend's `ACCELERATOR` ones). Every biped (a `robots`
  name or an MJCF path) shares one set.

  Args:
    robot: env name.
    backend: `jax.default_backend()` ("cpu", "gpu", ...; None: no batch settings); an
      accelerator other than the CPU takes the GPU's batch.
    num_envs: the user's batch, if they chose one: the batch settings follow it (an int, or a
      string of one; anything else is left to the config's validation).
  """
  accelerator = ACCELERATOR if backend not in (None, "cpu") else {}
  if not envs.is_biped(robot):
    return dict(accelerator)
  out = {**BIPED, **accelerator}
  if backend is None and num_envs is None:
    return out
  try:
    batch = int(num_envs)
  except (TypeError, ValueError):
    batch = BIPED_NUM_ENVS.get(backend, BIPED_NUM_ENVS["gpu"])
  out["num_envs"] = batch
  out.update(batch_defaults(batch))
  return out
