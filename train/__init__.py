"""Training: recurrent PPO with the oracle-supervised loss (paper eqs. 8-9).

  train.networks   LSTM actor / MLP critic, observation normalizer, export + `load_exported`
  train.losses     GAE, PPO and supervised loss terms
  train.ppo        `PPOConfig`, method presets, `TrainingState`, `make_ppo`, `train`
  train.wrappers   Playground-style `State`, episode / auto-reset / vmap wrappers
  train.envs       env registry (`make(name, **kwargs)`) and small test envs
  train.checkpoint orbax checkpoints
  train.api        `train(robot=..., method=..., out=..., progress_fn=...)`: in-process training
  train.run        `python -m train.run --robot NAME --method {bor,or,resrl,il} ...`, its CLI

`train.train` is `train.api.train`.
"""

# First: imports mujoco.mjx without its notice about the optional warp backend on stdout.
from wbc_jax import mjx_import  # pylint: disable=unused-import


def __getattr__(name):
  # `train.train` without importing the trainer at package import (and without importing
  # `train.run`'s siblings before `python -m train.run` runs it).
  if name == "train":
    from train import api  # pylint: disable=g-import-not-at-top
    return api.train
  raise AttributeError(f"module 'train' has no attribute {name!r}")
