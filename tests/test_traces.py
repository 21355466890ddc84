"""train.traces: a kept program computes what tracing does, and another key, other shapes or a
damaged file give a fresh trace, never a wrong program."""

import dataclasses
import logging
import pickle
import typing

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from train import envs
from train import ppo as ppo_lib
from train import trainer
from train import traces


class State(typing.NamedTuple):
  x: jax.Array
  n: jax.Array


@jax.jit
def step(s: State, k: jax.Array):
  return State(s.x * 2.0 + k, s.n + 1), {"sum": jnp.sum(s.x)}


def _args(size=3):
  return State(jnp.arange(float(size)), jnp.int32(0)), jnp.float32(0.5)


def _files(folder):
  return sorted(folder.glob(f"*{traces.SUFFIX}"))


def test_a_kept_program_loads_and_computes_what_tracing_does(tmp_path):
  args = _args()
  first = traces.Program(step, args, "step", str(tmp_path), "key")
  assert not first.loaded and len(_files(tmp_path)) == 1
  second = traces.Program(step, args, "step", str(tmp_path), "key")
  assert second.loaded
  want = step(*args)
  for program in (first, second):
    got = program.compile()(*args)
    assert isinstance(got[0], State)
    jax.tree.map(np.testing.assert_array_equal, got, want)
  assert jax.tree.structure(second.out_shape) == jax.tree.structure(want)
  assert [a.shape for a in jax.tree.leaves(second.out_shape)] == [
      a.shape for a in jax.tree.leaves(want)]


def test_another_key_or_other_shapes_trace_anew(tmp_path):
  traces.Program(step, _args(), "step", str(tmp_path), "key")
  assert not traces.Program(step, _args(), "step", str(tmp_path), "another key").loaded
  longer = _args(4)
  program = traces.Program(step, longer, "step", str(tmp_path), "key")
  assert not program.loaded
  np.testing.assert_array_equal(program.compile()(*longer)[0].x, step(*longer)[0].x)
  assert len(_files(tmp_path)) == 3


def test_a_damaged_file_is_traced_again_with_a_warning(tmp_path, caplog):
  args = _args()
  traces.Program(step, args, "step", str(tmp_path), "key")
  (path,) = _files(tmp_path)
  path.write_bytes(b"not a program")
  with caplog.at_level(logging.WARNING, logger="train.traces"):
    program = traces.Program(step, args, "step", str(tmp_path), "key")
  assert not program.loaded and "traced as usual" in caplog.text
  np.testing.assert_array_equal(program.compile()(*args)[0].x, step(*args)[0].x)
  # A file that unpickles but holds no program: the same.
  (path,) = _files(tmp_path)
  path.write_bytes(pickle.dumps({"exported": b"not a program", "out_tree": None}))
  program = traces.Program(step, args, "step", str(tmp_path), "key")
  assert not program.loaded
  np.testing.assert_array_equal(program.compile()(*args)[0].x, step(*args)[0].x)


def test_without_a_folder_nothing_is_kept(tmp_path):
  program = traces.Program(step, _args(), "step", None, "key")
  assert not program.loaded and not _files(tmp_path)
  np.testing.assert_array_equal(program.compile()(*_args())[0].x, step(*_args())[0].x)


def test_the_folder_follows_the_compilation_cache_and_the_switch(monkeypatch, tmp_path):
  before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)
  try:
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    assert traces.folder() == str(tmp_path / "traces")
    monkeypatch.setenv(traces.ENV_SWITCH, "0")
    assert traces.folder() is None
    monkeypatch.delenv(traces.ENV_SWITCH)
    jax.config.update("jax_enable_compilation_cache", False)
    assert traces.folder() is None
  finally:
    jax.config.update("jax_enable_compilation_cache", before[0])
    jax.config.update("jax_compilation_cache_dir", before[1])


def test_an_env_that_cannot_be_fingerprinted_keeps_no_programs(monkeypatch, tmp_path, caplog):
  monkeypatch.setattr(traces, "folder", lambda: str(tmp_path))

  class Env(typing.NamedTuple):
    robot: typing.Any
    config: typing.Any = None

  class Bare:  # no config: two of them could be built differently
    robot = None

  with caplog.at_level(logging.WARNING, logger="train.traces"):
    assert traces.run_key({"num_envs": 4}, Env(lambda: None)) is None
    assert traces.run_key({"num_envs": 4}, Bare()) is None
  assert caplog.text.count("not kept") == 2
  assert traces.run_key({"num_envs": 4}, Env(None)) == traces.fingerprint(
      {"num_envs": 4}, traces.env_digest(Env(None)))


def test_the_key_follows_the_envs_own_config(monkeypatch, tmp_path):
  from train.envs import point_mass  # pylint: disable=import-outside-toplevel
  monkeypatch.setattr(traces, "folder", lambda: str(tmp_path))
  cfg = {"num_envs": 4}
  make = lambda **kw: point_mass.PointMassOracle(point_mass.PointMassConfig(**kw), residual=True)
  key = traces.run_key(cfg, make())
  assert key == traces.run_key(cfg, make())
  assert key != traces.run_key(cfg, make(oracle_bias=1.0))  # built from another config
  assert key != traces.run_key(cfg, point_mass.PointMassOracle(point_mass.PointMassConfig(),
                                                               residual=False))


def test_the_fingerprint_follows_config_and_robot():
  import robots  # pylint: disable=import-outside-toplevel
  key = traces.fingerprint({"num_envs": 4}, "robot")
  assert key == traces.fingerprint({"num_envs": 4}, "robot")
  assert key != traces.fingerprint({"num_envs": 8}, "robot")
  assert key != traces.fingerprint({"num_envs": 4}, "another robot")

  class Env(typing.NamedTuple):
    robot: typing.Any

  kangaroo = traces.robot_digest(Env(robots.load("kangaroo")))
  assert kangaroo == traces.robot_digest(Env(robots.load("kangaroo")))
  assert kangaroo != traces.robot_digest(Env(robots.load("bruce")))


def test_the_run_key_leaves_out_only_the_host_loops_fields(monkeypatch, tmp_path):
  monkeypatch.setattr(traces, "folder", lambda: str(tmp_path))

  class Env(typing.NamedTuple):
    robot: typing.Any
    config: typing.Any = None

  cfg = ppo_lib.config_to_dict(ppo_lib.make_config("bor", num_envs=4))
  key = traces.run_key(cfg, Env(None))
  for name, value in [("seed", 7), ("num_timesteps", 10**9), ("num_evals", 3),
                      ("checkpoint_every", 5), ("keep_checkpoints", 1)]:
    assert name in cfg
    assert traces.run_key({**cfg, name: value}, Env(None)) == key, name
  for name, value in [("num_envs", 8), ("unroll_length", 7), ("learning_rate", 1e-3),
                      ("eval_length", 11), ("w_sup", 1.0)]:
    assert traces.run_key({**cfg, name: value}, Env(None)) != key, name


@pytest.mark.parametrize("rollout_loop", ["scan", "host"])
def test_a_second_training_run_loads_every_program_and_trains_the_same(tmp_path, monkeypatch,
                                                                       empty_compile_cache,
                                                                       rollout_loop):
  monkeypatch.setattr(traces, "folder", lambda: str(tmp_path))
  loaded = []
  original = traces.Program.__init__

  def spy(self, *a, **kw):
    original(self, *a, **kw)
    loaded.append((self.name, self.loaded))

  monkeypatch.setattr(traces.Program, "__init__", spy)
  executables = []
  compile_original = traces.Program.compile

  def compile_spy(self):
    out = compile_original(self)
    executables.append((self.name, self.executable_loaded))
    return out

  monkeypatch.setattr(traces.Program, "compile", compile_spy)
  cfg = ppo_lib.make_config("bor", num_envs=4, unroll_length=8, num_minibatches=2,
                            episode_length=20, num_timesteps=4 * 8 * 2, num_evals=2,
                            eval_episodes=4, eval_length=10, rollout_loop=rollout_loop,
                            **{"network.lstm_sizes": (16, 16),
                               "network.policy_hidden_sizes": (32,),
                               "network.value_hidden_sizes": (32, 32)})
  env = envs.make("point_mass_oracle", residual=cfg.residual)
  first = trainer.train(env, cfg)
  rollout = ["rollout_act", "rollout_finish"] if rollout_loop == "host" else ["rollout_step"]
  names = sorted(["evaluator", "reset", "update_step"] + rollout)
  assert sorted(loaded) == [(n, False) for n in names]
  assert sorted(executables) == [(n, False) for n in names]
  assert len(_files(tmp_path)) == len(names)
  assert len(list(tmp_path.glob(f"*{traces.EXECUTABLE_SUFFIX}"))) == len(names)
  loaded.clear()
  executables.clear()
  second = trainer.train(env, cfg)
  assert sorted(loaded) == [(n, True) for n in names]
  assert sorted(executables) == [(n, True) for n in names]  # nothing lowered or compiled
  # Rows by step: an evaluation that finishes compiling late has its own row, so the order of
  # the rows depends on timing.
  losses = lambda r: {m["env_steps"]: m["loss/total"] for m in r.metrics if "loss/total" in m}
  evals = lambda r: {m["eval/env_steps"]: {k: v for k, v in m.items()
                                           if k.startswith("eval/") and not k.endswith("_s")}
                     for m in r.metrics if "eval/env_steps" in m}
  assert losses(first) == losses(second) and len(losses(first)) == 2
  assert evals(first) == evals(second) and sorted(evals(first)) == [0, 64]
  jax.tree.map(np.testing.assert_array_equal, first.training_state.params,
               second.training_state.params)
  if rollout_loop == "host":  # what follows does not depend on the rollout's loop
    return
  # Another seed and a longer run load the same programs, and train as a run that traces.
  other = dataclasses.replace(cfg, seed=1, num_timesteps=2 * cfg.num_timesteps)
  loaded.clear()
  third = trainer.train(env, other)
  assert sorted(loaded) == [(n, True) for n in names]
  monkeypatch.setattr(traces, "folder", lambda: None)
  traced = trainer.train(env, other)
  assert losses(third) == losses(traced) and len(losses(third)) == 4
  assert losses(third)[32] != losses(first)[32]  # the seed reached the run


def test_compiler_options_reach_xla_both_traced_and_kept(tmp_path, monkeypatch):
  # XLA rejects an option it does not know: the options reach the compile on both paths.
  bad = {"xla_no_such_option_at_all": 1}
  for folder in (None, str(tmp_path), str(tmp_path)):  # traced, then exported, then loaded
    program = traces.Program(step, _args(), "step", folder, "key" if folder else None, bad)
    try:
      program.compile()
    except Exception as e:  # pylint: disable=broad-except
      assert "xla_no_such_option_at_all" in str(e), e
    else:
      raise AssertionError("an unknown XLA option compiled")
  good = traces.Program(step, _args(), "step", str(tmp_path), "key",
                        {"xla_gpu_autotune_level": 0})
  out, _ = good.compile()(*_args())
  np.testing.assert_array_equal(out.x, [0.5, 2.5, 4.5])
  # Without autotuning for the env, its programs skip it on a GPU only.
  cfg = ppo_lib.PPOConfig(env_autotune=False)
  assert trainer.env_compiler_options(cfg) is None  # this CPU
  gpu = [type("Device", (), {"platform": "gpu"})()]
  monkeypatch.setattr(jax, "devices", lambda *a: gpu)
  assert trainer.env_compiler_options(cfg) == {"xla_gpu_autotune_level": 0}
  assert trainer.env_compiler_options(dataclasses.replace(cfg, env_autotune=True)) is None


@pytest.fixture
def empty_compile_cache(tmp_path):
  """JAX's persistent compilation cache in an empty folder of its own (that every compile,
  however quick, fills), so that no program of the test run's shared cache answers a compile
  here; the run's cache is restored after."""
  from jax.experimental.compilation_cache import compilation_cache as cc  # pylint: disable=g-import-not-at-top
  keys = ("jax_enable_compilation_cache", "jax_compilation_cache_dir",
          "jax_persistent_cache_min_compile_time_secs")
  before = {k: getattr(jax.config, k) for k in keys}
  cc.reset_cache()
  jax.config.update("jax_enable_compilation_cache", True)
  jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax_cache"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  try:
    yield
  finally:
    for k, v in before.items():
      jax.config.update(k, v)
    cc.reset_cache()


def test_a_kept_executable_loads_per_options_and_a_damaged_one_compiles_again(
    tmp_path, caplog, empty_compile_cache):
  args = _args()
  want = step(*args)
  execs = lambda: sorted(tmp_path.glob(f"*{traces.EXECUTABLE_SUFFIX}"))
  first = traces.Program(step, args, "step", str(tmp_path), "key")
  jax.tree.map(np.testing.assert_array_equal, first.compile()(*args), want)
  assert not first.executable_loaded and len(execs()) == 1
  second = traces.Program(step, args, "step", str(tmp_path), "key")
  got = second.compile()(*args)
  assert second.executable_loaded and isinstance(got[0], State)
  jax.tree.map(np.testing.assert_array_equal, got, want)
  # Other compiler options are another executable, compiled and kept beside the first.
  other = traces.Program(step, args, "step", str(tmp_path), "key",
                         {"xla_gpu_autotune_level": 0})
  jax.tree.map(np.testing.assert_array_equal, other.compile()(*args), want)
  assert not other.executable_loaded and len(execs()) == 2
  # Without a folder, none is kept or loaded.
  assert not traces.Program(step, args, "step", None, None).executable_loaded
  for path in execs():
    path.write_bytes(b"not an executable")
  with caplog.at_level(logging.WARNING, logger="train.traces"):
    again = traces.Program(step, args, "step", str(tmp_path), "key")
    got = again.compile()(*args)
  assert not again.executable_loaded and "compiled as usual" in caplog.text
  jax.tree.map(np.testing.assert_array_equal, got, want)
  # The damaged one that it tried is gone (warned once); the other options' one is untouched.
  assert len(execs()) == 1


def test_an_executable_that_the_compilation_cache_answered_is_not_kept(tmp_path,
                                                                      empty_compile_cache):
  # XLA's CPU backend leaves its code out when it serializes an executable that it loaded from
  # the persistent cache, and such a copy fails when it runs: only fresh compiles are kept.
  args = _args()
  want = step(*args)
  execs = lambda d: sorted(d.glob(f"*{traces.EXECUTABLE_SUFFIX}"))
  one, two = tmp_path / "one", tmp_path / "two"
  jax.tree.map(np.testing.assert_array_equal,
               traces.Program(step, args, "step", str(one), "key").compile()(*args), want)
  assert len(execs(one)) == 1  # compiled here: kept
  # The same program in another folder: the persistent cache answers, and nothing is kept.
  jax.tree.map(np.testing.assert_array_equal,
               traces.Program(step, args, "step", str(two), "key").compile()(*args), want)
  assert execs(two) == []
  again = traces.Program(step, args, "step", str(two), "key")
  jax.tree.map(np.testing.assert_array_equal, again.compile()(*args), want)
  assert not again.executable_loaded
