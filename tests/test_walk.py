"""Closed-loop walking in C MuJoCo: planner (with step adjustment) + whole-body QP, all robots."""

import pytest

from wbc_jax import walk

pytestmark = pytest.mark.slow  # 2.5 s walks, 10-25 s each on a 2-core CPU


@pytest.mark.parametrize("name", ["kangaroo", "h1_2", "bruce"])
def test_walks_forward_without_falling(name):
  """2.5 s at 0.2 m/s from standing: no fall, DCM tracked within 3 cm, feet within 1 cm."""
  out = walk.walk(name, "0.2,0,0", 2.5, "mujoco")
  assert not out["fell"], out
  assert out["dcm_error_cm_mean"] < 3.0, out
  assert out["foot_error_cm_mean"] < 1.0, out
  assert out["qp_fallbacks"] == 0, out
