"""The learning-curve plot's smoothing (benchmarks/plot_learning.py)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import plot_learning  # noqa: E402  pylint: disable=g-import-not-at-top


def test_smooth_weights_by_finished_episodes():
  # Window 2: (1·1 + 0·3) / 4 = 0.25; a None value (weight 0 there) does not count.
  out = plot_learning.smooth([1.0, 0.0, None, 1.0], [1, 3, 0, 1], 2)
  np.testing.assert_allclose(out, [1.0, 0.25, 0.0, 1.0])
  # n = 1 returns the raw values (None as NaN).
  raw = plot_learning.smooth([0.5, None], [0, 0], 1)
  assert raw[0] == 0.5 and np.isnan(raw[1])
  # No weight yet in the window: NaN, not a division error.
  assert np.isnan(plot_learning.smooth([1.0, 1.0], [0, 0], 2)).all()


@pytest.mark.parametrize("k", [1, 3])
def test_plot_writes_png(tmp_path, k):
  rows = [{"env_steps": 100 * i, "episode/return": 1.0, "episode/success": i % 2,
           "episode/length": 10 + i, "episode/count": 1.0, "policy/sup_error": 5.0 - i * 0.1}
          for i in range(1, 8)]
  rows[3].update({"eval/success": 0.5, "eval/env_steps": 400})
  path = tmp_path / "m.jsonl"
  path.write_text("".join(json.dumps(r) + "\n" for r in rows))
  out = tmp_path / "curve.png"
  subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "plot_learning.py"),
                  f"A={path}", "--out", str(out), "--smooth", str(k)], check=True)
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
