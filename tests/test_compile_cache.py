"""`train.run` turns JAX's persistent compilation cache on by default, in a user-level folder
that the user can move or turn off."""

import os
import subprocess
import sys

import jax
import pytest

from train import run


def test_cache_folder_default_environment_flag_and_off(monkeypatch, tmp_path):
  monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
  default = run.compile_cache_dir(None)
  assert default == os.path.abspath(os.path.expanduser(os.path.join("~", ".cache", "mjx_dcm",
                                                                    "jax")))
  monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
  assert run.compile_cache_dir(None) == str(tmp_path / "env")
  assert run.compile_cache_dir(str(tmp_path / "flag")) == str(tmp_path / "flag")
  for off in ("off", "OFF", "none", ""):
    assert run.compile_cache_dir(off) is None


def test_enable_and_disable(tmp_path):
  before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)
  try:
    run.enable_compile_cache(str(tmp_path / "c"))
    assert os.path.isdir(tmp_path / "c")
    assert jax.config.jax_enable_compilation_cache
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    run.enable_compile_cache(None)
    assert not jax.config.jax_enable_compilation_cache
  finally:
    jax.config.update("jax_enable_compilation_cache", before[0])
    jax.config.update("jax_compilation_cache_dir", before[1])


def test_even_a_quick_compile_is_kept(tmp_path):
  """A program that compiles in milliseconds (a training state's init, say) is written to the
  cache too, so that a warm start compiles nothing."""
  # pylint: disable-next=import-outside-toplevel
  from jax.experimental.compilation_cache import compilation_cache as cc
  before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir,
            jax.config.jax_persistent_cache_min_compile_time_secs)
  try:
    cc.reset_cache()
    run.enable_compile_cache(str(tmp_path / "c"))
    jax.jit(lambda x: x * 3.0 + 0.25)(jax.numpy.arange(7.0)).block_until_ready()
    assert os.listdir(tmp_path / "c")
  finally:
    jax.config.update("jax_enable_compilation_cache", before[0])
    jax.config.update("jax_compilation_cache_dir", before[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[2])
    cc.reset_cache()


def test_unwritable_cache_folder_is_a_one_line_error(tmp_path):
  blocker = tmp_path / "file"
  blocker.write_text("")
  with pytest.raises(SystemExit, match="--compile-cache"):
    run.enable_compile_cache(str(blocker / "cache"))


@pytest.mark.slow
def test_a_run_fills_the_folder_it_is_given_and_none_when_off(tmp_path):
  base = [sys.executable, "-m", "train.run", "--robot", "point_mass_oracle", "--num-envs", "4",
          "--num-timesteps", "32", "--set", "unroll_length=8", "--set", "network.lstm_sizes=8,8",
          "--set", "network.policy_hidden_sizes=8", "--set", "network.value_hidden_sizes=8"]
  env = {**os.environ, "JAX_PLATFORMS": "cpu"}
  env.pop("JAX_COMPILATION_CACHE_DIR", None)
  cache = tmp_path / "cache"
  p = subprocess.run(base + ["--out", str(tmp_path / "a"), "--compile-cache", str(cache)],
                     env=env, capture_output=True, text=True, timeout=600)
  assert p.returncode == 0, p.stderr[-2000:]
  entries = os.listdir(cache)
  assert any(e.startswith("jit_rollout_step") for e in entries), entries
  assert any(e.startswith("jit_update_step") for e in entries), entries
  # Off: the run writes into no cache (HOME points to an empty folder, so the default is there).
  env["HOME"] = str(tmp_path / "home")
  p = subprocess.run(base + ["--out", str(tmp_path / "b"), "--compile-cache", "off"], env=env,
                     capture_output=True, text=True, timeout=600)
  assert p.returncode == 0, p.stderr[-2000:]
  assert not os.path.exists(tmp_path / "home" / ".cache" / "mjx_dcm")
