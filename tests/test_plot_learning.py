"""The learning-curve plot (benchmarks/plot_learning.py), run as a script: its smoothing, read from
the drawn lines it prints with `--print-series`, and the PNG it writes."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "benchmarks", "plot_learning.py")


def _write_metrics(path, success, count):
  """A metrics.jsonl of one row per update with these episode/success and episode/count values."""
  rows = [{"env_steps": 100 * (i + 1), "episode/return": 1.0, "episode/success": s,
           "episode/length": 10.0, "episode/count": c, "policy/sup_error": 1.0}
          for i, (s, c) in enumerate(zip(success, count))]
  path.write_text("".join(json.dumps(r) + "\n" for r in rows))
  return path


def _smoothed_success(tmp_path, runs, k):
  """{label: the training success line drawn} for runs {label: (success, count)} at --smooth k."""
  specs = [f"{label}={_write_metrics(tmp_path / f'{label}.jsonl', *v)}"
           for label, v in runs.items()]
  proc = subprocess.run([sys.executable, SCRIPT, *specs, "--out", str(tmp_path / f"s{k}.png"),
                         "--smooth", str(k), "--print-series"],
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode == 0, proc.stderr[-3000:]
  lines = [json.loads(l) for l in proc.stdout.splitlines() if l.startswith("{")]
  return {l["label"][:-len(" (training)")]: np.asarray(l["y"]) for l in lines
          if l["panel"] == "success" and l["label"].endswith(" (training)")}


def test_smooth_weights_by_finished_episodes(tmp_path):
  out = _smoothed_success(tmp_path, {"a": ([1.0, 0.0, None, 1.0], [1, 3, 0, 1]),
                                     "b": ([1.0, 1.0], [0, 0])}, 2)
  # Window 2: (1·1 + 0·3) / 4 = 0.25; a None value (weight 0 there) does not count.
  np.testing.assert_allclose(out["a"], [1.0, 0.25, 0.0, 1.0])
  # No weight yet in the window: NaN, not a division error.
  assert np.isnan(out["b"]).all()
  # n = 1 returns the raw values (None as NaN).
  raw = _smoothed_success(tmp_path, {"c": ([0.5, None], [0, 0])}, 1)["c"]
  assert raw[0] == 0.5 and np.isnan(raw[1])


@pytest.mark.parametrize("k", [1, 3])
def test_plot_writes_png(tmp_path, k):
  rows = [{"env_steps": 100 * i, "episode/return": 1.0, "episode/success": i % 2,
           "episode/length": 10 + i, "episode/count": 1.0, "policy/sup_error": 5.0 - i * 0.1}
          for i in range(1, 8)]
  rows[3].update({"eval/success": 0.5, "eval/env_steps": 400})
  path = tmp_path / "m.jsonl"
  path.write_text("".join(json.dumps(r) + "\n" for r in rows))
  out = tmp_path / "curve.png"
  subprocess.run([sys.executable, SCRIPT, f"A={path}", "--out", str(out), "--smooth", str(k)],
                 check=True, timeout=120)
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
