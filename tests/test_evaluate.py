"""train.evaluate: Base, Oracle and learned policies share one compiled evaluation per env."""

import jax.numpy as jnp
import numpy as np
import pytest

from train import evaluate
from train import evaluator as evaluator_lib
from train import export as export_lib
from train import networks as networks_lib
from train.envs import mbc as mbc_lib


@pytest.fixture
def built(monkeypatch):
  """Each evaluation program that `make_evaluator` builds, and the weights each run gets; the
  runs return fixed episodes instead of compiling."""
  programs, weights = [], []

  def make_evaluator(env, policy, num_episodes, episode_length, record_qpos=False, record=None):
    programs.append((env, num_episodes, episode_length))

    def run(params, key, beta=None):
      weights.append((tuple(np.asarray(params[0]).tolist()) if params != () else None,
                      None if beta is None else float(beta)))
      zero = jnp.zeros((num_episodes,))
      return evaluator_lib.Episodes(
          steps=zero + 10, terminated=zero, reward=zero,
          metrics={"dcm_error": zero, "foot_error": zero, "return_no_torque": zero})

    return run

  monkeypatch.setattr(evaluator_lib, "make_evaluator", make_evaluator)
  evaluate._PROGRAM.clear()
  yield programs, weights
  evaluate._PROGRAM.clear()


def _exported(residual, network_config, observation_size):
  return export_lib.ExportedPolicy(None, None, {"residual": residual,
                                               "observation_size": observation_size},
                                   network_config, params=("actor", "normalizer"))


def test_oracle_base_and_learned_policies_compile_one_evaluation(built):
  programs, weights = built
  kw = dict(beta=1.0, episodes=2, seconds=0.05)
  for policy in ("oracle", "base"):
    assert evaluate.evaluate("bruce", policy, **kw)["success_rate"] == 100.0
  assert len(programs) == 1
  env = programs[0][0]
  assert env.residual and programs[0][1:] == (2, 10)
  n = env.observation_size["state"][0]
  default = networks_lib.NetworkConfig()
  evaluate.evaluate("bruce", "learned", exported=_exported(True, default, n), **kw)
  # Trained with train.params' biped std settings and another critic: the same mean action.
  trained = networks_lib.NetworkConfig(init_log_std=-3.5, max_log_std=-3.0,
                                       value_hidden_sizes=(64,))
  evaluate.evaluate("bruce", "learned", exported=_exported(False, trained, n), **kw)
  assert len(programs) == 1  # the same env and actor: the same program
  # β is an argument of the program: a β sweep compiles once.
  evaluate.evaluate("bruce", "base", beta=0.5, episodes=2, seconds=0.05)
  assert len(programs) == 1
  W = evaluator_lib.MIX_WEIGHTS
  assert weights == [(W["oracle"], 1.0), (W["base"], 1.0), (W["residual"], 1.0),
                     (W["direct"], 1.0), (W["base"], 0.5)]
  # A scripted policy evaluates with the held program's network, whichever it is.
  small = networks_lib.NetworkConfig(lstm_sizes=(8,), policy_hidden_sizes=(8,))
  evaluate.evaluate("bruce", "learned", exported=_exported(True, small, n), **kw)
  evaluate.evaluate("bruce", "oracle", **kw)
  assert len(programs) == 2
  # Another episode count is another program; MBC has its own env, and its own β sweep.
  evaluate.evaluate("bruce", "base", beta=0.5, episodes=3, seconds=0.05)
  assert len(programs) == 3
  for beta in (1.0, 0.5):
    evaluate.evaluate("bruce", "mbc", beta=beta, episodes=2, seconds=0.05)
  assert len(programs) == 4 and isinstance(programs[-1][0], mbc_lib.MBC)
  assert weights[-2:] == [(None, 1.0), (None, 0.5)]
  # A β that the env's randomization cannot take fails before anything is built.
  with pytest.raises(ValueError, match="beta"):
    evaluate.evaluate("bruce", "base", beta=2.5, episodes=2, seconds=0.05)
  assert len(programs) == 4


def test_evaluations_that_alternate_between_envs_compile_each_env_once(built):
  programs, _ = built
  kw = dict(episodes=2, seconds=0.05)
  for policy, beta in (("oracle", 1.0), ("mbc", 1.0), ("base", 1.0), ("mbc", 0.5),
                       ("base", 0.5), ("oracle", 1.0)):
    evaluate.evaluate("bruce", policy, beta=beta, **kw)
  assert len(programs) == 2
  assert [isinstance(p[0], mbc_lib.MBC) for p in programs] == [False, True]
  # Past `MAX_PROGRAMS` envs, the least recently used program goes.
  for episodes in range(3, 3 + evaluate.MAX_PROGRAMS):
    evaluate.evaluate("bruce", "base", beta=1.0, episodes=episodes, seconds=0.05)
  assert len(programs) == 2 + evaluate.MAX_PROGRAMS
  evaluate.evaluate("bruce", "mbc", beta=1.0, **kw)
  assert len(programs) == 3 + evaluate.MAX_PROGRAMS


def test_bad_policies_and_mismatched_exports_are_one_line_errors(built):
  with pytest.raises(ValueError, match="unknown policy 'orcale'"):
    evaluate.evaluate("bruce", "orcale", episodes=1, seconds=0.05)
  with pytest.raises(ValueError, match="needs `exported`"):
    evaluate.evaluate("bruce", "learned", episodes=1, seconds=0.05)
  with pytest.raises(ValueError, match="observes 3 values"):
    evaluate.evaluate("bruce", "learned", episodes=1, seconds=0.05,
                      exported=_exported(True, networks_lib.NetworkConfig(), 3))
  assert built[1] == []  # nothing ran
