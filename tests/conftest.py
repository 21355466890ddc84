"""Fixtures shared by several test modules.

Each fixture hands out a small builder function (the tests call it with their own arguments):
  standing     `(name, perturb=0.0, seed=0) -> (robot, dyn, ref)`: a robot at its standing
               keyframe (optionally perturbed) and task references that hold it there
               (test_wbc, test_wrench, test_dense_ip, test_wbc_benchmark).
  cast         `(tree, dtype) -> tree` of jnp arrays of that dtype.
  random_qps   `(n, m, p, count, seed=0) -> [Q, q, A, b, G, h]`, stacked random QPs
               (test_dense_ip, test_env).

The suite runs on pytest-xdist's workers (`-n auto --dist loadscope` in pyproject.toml): each
module (or class) runs whole on one worker, and a machine gets one worker per core, at most one
per `GB_PER_WORKER` of memory. All of them, and the processes they start (CLIs, notebook
kernels), share one JAX persistent compilation cache for the run (`pytest_configure`): a program
that several modules build (a robot's env step, an evaluation) compiles once. A
$JAX_COMPILATION_CACHE_DIR that is set already is used as it is.
"""

import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import robots
import wbc_jax
from wbc_jax import controller


def _standing(name, perturb=0.0, seed=0):
  r = robots.load(name)
  m = r.mj_model
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  if perturb:
    rng = np.random.default_rng(seed)
    d.qpos[7:] += perturb * rng.normal(size=m.nq - 7)
    d.qvel[:] = 5 * perturb * rng.normal(size=m.nv)
  wbc_jax.forward_mujoco(m, d)
  spec = wbc_jax.DynamicsSpec.from_robot(r)
  dyn = wbc_jax.from_mujoco(m, d, spec)
  com = np.asarray(dyn.com)
  ref = controller.TaskReferences(
      dcm=com, vrp=com, foot_pos=np.asarray(dyn.foot_pos), foot_vel=np.zeros((2, 3)),
      foot_acc=np.zeros((2, 3)), foot_yaw=np.zeros(2), foot_yaw_rate=np.zeros(2),
      stance=np.ones(2))
  return r, dyn, ref


def _cast(tree, dtype):
  return jax.tree.map(lambda x: jnp.asarray(x, dtype), tree)


def _random_qp(n, m, p, rng):
  """Strictly convex, strictly feasible, with some inequalities active at the optimum."""
  L = rng.normal(size=(n, n))
  Q = L @ L.T / n + 0.1 * np.eye(n)
  q = rng.normal(size=n)
  x0 = rng.normal(size=n)
  A = rng.normal(size=(m, n))
  G = rng.normal(size=(p, n))
  return Q, q, A, A @ x0, G, G @ x0 + rng.uniform(0.0, 1.0, size=p)


def _random_qps(n, m, p, count, seed=0):
  rng = np.random.default_rng(seed)
  return [np.stack(a) for a in zip(*[_random_qp(n, m, p, rng) for _ in range(count)])]


@pytest.fixture(scope="module")
def standing():
  return _standing


@pytest.fixture(scope="module")
def cast():
  return _cast


@pytest.fixture(scope="module")
def random_qps():
  return _random_qps


# A worker holds its modules' compiled programs (up to ~6 GB), a notebook test a kernel beside it.
GB_PER_WORKER = 8


def pytest_xdist_auto_num_workers(config):
  """`-n auto`: one worker per available core, at most one per GB_PER_WORKER of memory."""
  cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
  memory_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
  return max(1, min(cores or 1, int(memory_gb // GB_PER_WORKER)))



_RUN_CACHE = "MJX_DCM_TEST_JAX_CACHE"  # the run's own cache folder, removed at its end


def pytest_configure(config):
  """One compilation cache for the whole run. The controller makes it before the workers start,
  so that they, and every process they start, inherit $JAX_COMPILATION_CACHE_DIR."""
  if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    path = tempfile.mkdtemp(prefix="mjx_dcm_tests_jax_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_RUN_CACHE] = path
  # jax read its environment when conftest imported it.
  jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def pytest_unconfigure(config):
  if not hasattr(config, "workerinput") and os.environ.get(_RUN_CACHE):
    shutil.rmtree(os.environ.pop(_RUN_CACHE), ignore_errors=True)


# The longest scopes (module, or class in test_notebooks.py), longest first, from the suite's
# `--durations` on a 2-core CPU: they start first, so that the workers finish together instead of
# one of them running a 10-minute notebook after the rest is done. pyproject.toml turns off
# xdist's own order (by the number of tests per scope), which put these single-test scopes last.
LONGEST_FIRST = (
    "tests/test_notebooks.py::TestPaperTables",  # ~600 s
    "tests/test_notebooks.py::TestTrainBor",  # ~450 s
    "tests/test_notebooks.py::TestCustomRobot",  # ~300 s
    "tests/test_env.py",  # ~600 s in all, over several tests
    "tests/test_reproduce.py",
    "tests/test_ppo_training.py",
    "tests/test_tick.py",
    "tests/test_replay.py",
)


def pytest_collection_modifyitems(items):
  def rank(item):
    for i, prefix in enumerate(LONGEST_FIRST):
      if item.nodeid.startswith(prefix):
        return i
    return len(LONGEST_FIRST)
  items.sort(key=rank)  # stable: the rest keeps its order
