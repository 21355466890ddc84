"""Multi-process data parallelism for real: 2 processes on localhost through `jax.distributed`.

`tests/test_multi_device.py` checks 2 virtual devices inside one process; here two separate
`python -m train.run --distributed` processes (1 CPU device each, CPU collectives through gloo)
train together for two updates, and the result must equal one ordinary process with the same
global batch (`--num-envs` is the global batch in both), to float tolerance: the exported policy
params and observation statistics, and every loss of `metrics.jsonl`.

Both processes get the same `--out`, as `train.run` expects of a multi-host run (a shared
filesystem, docs/multi_gpu.md): orbax writes the checkpoint from all processes into one directory
(each process its own `ocdbt.process_<i>` part), while only process 0 writes `config.json`,
`metrics.jsonl`, `tb/` and `export/`. So `metrics.jsonl` holding exactly one line per update
also shows that process 1 wrote none. The single-process reference gets its own `--out`.

The coordinator port is picked at runtime (a free localhost port); every process runs under a
deadline, all are killed as soon as one fails (the other would otherwise wait for its peer), and
a failure shows every process's stdout and stderr. Each process compiles from scratch (its own
empty JAX_COMPILATION_CACHE_DIR). gloo, jax 0.10's default CPU collectives, is also set
explicitly (JAX_CPU_COLLECTIVES_IMPLEMENTATION); `train.run` itself needs no change for it.
"""

import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from flax import serialization

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TIMEOUT_S = 480  # measured 35 s for the whole module on a 2-core CPU (105 s on a loaded one)
UPDATES = 2
NUM_ENVS = 4
UNROLL = 8
# Relative to each leaf's largest magnitude; measured: params 1.6e-6 (an LSTM bias), losses 1e-7
# (summation order of the all-reduced gradient).
RTOL = 1e-5
# Losses like loss/policy are small differences of O(1) terms: absolute floor.
METRIC_ATOL = 1e-5

TRAIN_ARGS = ["--robot", "point_mass_oracle", "--num-envs", str(NUM_ENVS),
              "--num-timesteps", str(UPDATES * NUM_ENVS * UNROLL), "--seed", "0",
              "--set", f"unroll_length={UNROLL}", "--set", "num_minibatches=2",
              "--set", "network.lstm_sizes=16,16"]


def _free_port() -> int:
  with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _base_env(cache_dir) -> dict:
  env = {k: v for k, v in os.environ.items()
         if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                              "JAX_LOCAL_DEVICE_IDS"))}
  env["JAX_PLATFORMS"] = "cpu"
  # gloo is jax 0.10's default for CPU collectives; pinned so the test does not depend on it.
  env["JAX_CPU_COLLECTIVES_IMPLEMENTATION"] = "gloo"
  # One device per process (an inherited --xla_force_host_platform_device_count would not hurt
  # with --devices 1, but keep the setup exactly 2 processes x 1 device).
  env.pop("XLA_FLAGS", None)
  # A compilation cache of this job alone (train.run otherwise shares one under ~/.cache).
  env["JAX_COMPILATION_CACHE_DIR"] = str(cache_dir)
  return env


def _run_all(jobs, timeout_s: float):
  """Starts every (name, argv, env, log_dir) job at once; waits for all of them.

  Returns {name: (returncode, stdout, stderr)}. A job that fails makes the others be killed
  (a process of a distributed run would block on its dead peer), and so does the deadline.
  """
  procs = {}
  for name, argv, env, log_dir in jobs:
    os.makedirs(log_dir, exist_ok=True)
    out = open(os.path.join(log_dir, f"{name}.stdout"), "w+")
    err = open(os.path.join(log_dir, f"{name}.stderr"), "w+")
    procs[name] = (subprocess.Popen(argv, cwd=REPO, env=env, stdout=out, stderr=err), out, err)
  deadline = time.monotonic() + timeout_s
  timed_out = False
  try:
    while True:
      codes = {n: p.poll() for n, (p, _, _) in procs.items()}
      if all(c is not None for c in codes.values()):
        break
      if any(c not in (None, 0) for c in codes.values()):
        time.sleep(5)  # let a peer print its own error first
        break
      if time.monotonic() > deadline:
        timed_out = True
        break
      time.sleep(0.5)
  finally:
    for p, _, _ in procs.values():
      if p.poll() is None:
        p.kill()
      p.wait()
  results = {}
  for name, (p, out, err) in procs.items():
    out.seek(0)
    err.seek(0)
    results[name] = (p.returncode, out.read(), err.read())
    out.close()
    err.close()
  return results, timed_out


def _report(results, timed_out) -> str:
  lines = [f"timed out after {TIMEOUT_S} s" if timed_out else "a process failed"]
  for name, (rc, out, err) in results.items():
    lines += [f"===== {name}: returncode {rc}", "----- stdout", out[-3000:],
              "----- stderr", err[-6000:]]
  return "\n".join(lines)


def _load_export(run_dir):
  with open(os.path.join(run_dir, "export", "params.msgpack"), "rb") as f:
    return serialization.msgpack_restore(f.read())


def _flatten(tree, prefix=""):
  if isinstance(tree, dict):
    out = {}
    for k, v in tree.items():
      out.update(_flatten(v, f"{prefix}/{k}"))
    return out
  return {prefix: np.asarray(tree, np.float64)}


def _metrics(run_dir):
  with open(os.path.join(run_dir, "metrics.jsonl")) as f:
    return [json.loads(l) for l in f if l.strip()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """(distributed run dir, single-process run dir, results) after both trainings."""
  root = tmp_path_factory.mktemp("distributed")
  multi, single, logs = root / "multi", root / "single", root / "logs"
  cmd = [sys.executable, "-m", "train.run"]
  for attempt in range(2):  # a second try only if the picked port got taken meanwhile
    address = f"localhost:{_free_port()}"
    jobs = []
    for rank in range(2):
      env = _base_env(root / f"cache{attempt}_{rank}")
      env.update(JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(rank))
      jobs.append((f"process{rank}", cmd + ["--distributed", "--out", str(multi)] + TRAIN_ARGS,
                   env, str(logs)))
    jobs.append(("single", cmd + ["--out", str(single)] + TRAIN_ARGS,
                 _base_env(root / f"cache{attempt}_single"), str(logs)))
    results, timed_out = _run_all(jobs, TIMEOUT_S)
    failed = timed_out or any(rc != 0 for rc, _, _ in results.values())
    port_taken = any("address already in use" in err.lower() for _, _, err in results.values())
    if not (failed and port_taken and attempt == 0):
      break
  assert not failed, _report(results, timed_out)
  return multi, single, results


def test_two_processes_form_one_mesh(runs):
  _, _, results = runs
  out0 = results["process0"][1]
  # Process 0 reports the 2-process mesh and prints the progress; process 1 prints nothing of it.
  assert "on 2 devices (2 process(es) x 1, 2 envs each)" in out0, out0
  progress = lambda out: [l for l in out.splitlines() if l.startswith("update ")]
  assert len(progress(out0)) == UPDATES, out0
  assert not progress(results["process1"][1]), results["process1"][1]
  assert "on 2 devices" not in results["single"][1]


def test_only_process_0_writes_metrics_and_export(runs):
  multi, _, _ = runs
  metrics = _metrics(multi)
  # One line per update: process 1 (same --out) appended nothing.
  assert [m["update"] for m in metrics] == list(range(1, UPDATES + 1))
  assert metrics[-1]["env_steps"] == UPDATES * NUM_ENVS * UNROLL
  assert os.path.exists(multi / "export" / "config.json")
  # Both processes wrote their part of the orbax checkpoint.
  state = multi / "checkpoints" / str(UPDATES * NUM_ENVS * UNROLL) / "state"
  assert {"ocdbt.process_0", "ocdbt.process_1"} <= set(os.listdir(state)), os.listdir(state)


def test_exported_params_equal_one_process_with_the_same_global_batch(runs):
  multi, single, _ = runs
  a, b = _flatten(_load_export(single)), _flatten(_load_export(multi))
  assert sorted(a) == sorted(b)
  assert any(k.startswith("/policy/") for k in a) and "/obs_mean" in a and "/obs_std" in a
  worst = {k: float(np.max(np.abs(a[k] - b[k]))) / max(float(np.max(np.abs(a[k]))), 1e-30)
           for k in a}
  name = max(worst, key=worst.get)
  assert worst[name] < RTOL, (name, worst[name])


def test_losses_equal_one_process_with_the_same_global_batch(runs):
  multi, single, _ = runs
  m_single, m_multi = _metrics(single), _metrics(multi)
  assert len(m_single) == len(m_multi) == UPDATES
  keys = [k for k in m_single[0] if k.startswith(("loss/", "policy/", "grad_norm", "rollout/"))]
  assert {"loss/total", "loss/policy", "loss/value", "loss/sup", "loss/entropy"} <= set(keys)
  for update, (x, y) in enumerate(zip(m_single, m_multi), 1):
    for k in keys:
      assert abs(x[k] - y[k]) <= max(RTOL * abs(x[k]), METRIC_ATOL), (update, k, x[k], y[k])
    assert x["env_steps"] == y["env_steps"]
