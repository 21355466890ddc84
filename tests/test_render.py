"""Offscreen frames and mp4 videos for real: `wbc_jax.render` and `python -m wbc_jax.walk --video`.

These tests need an offscreen GL context and skip, with the reason, only where none can be made.
Headless on a CPU: MUJOCO_GL=egl with Mesa's llvmpipe (Debian: libegl1 libegl-mesa0
libgl1-mesa-dri libopengl0), as .ci/run sets up. Writing the mp4 needs imageio[ffmpeg] (or
mediapy and an ffmpeg on PATH); without them the video tests fail with `render`'s one-line error.
"""

import json
import math
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import robots
from wbc_jax import render
from wbc_jax import walk
from wbc_jax import walking

H, W = 360, 480  # render.renderer's frame size


@pytest.fixture(scope="module")
def kangaroo():
  """(model, data at the standing keyframe, renderer); skips the test where there is no GL."""
  m = robots.load("kangaroo").mj_model
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  mujoco.mj_forward(m, d)
  try:
    r = render.renderer(m)
  except RuntimeError as e:
    pytest.skip(f"no offscreen GL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}); headless "
                f"on a CPU: MUJOCO_GL=egl with libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 "
                f"installed. {e}")
  yield m, d, r
  r.close()


def _assert_not_blank(f):
  """`f` is an (H, W, 3) uint8 picture with content, not one color (nor a few)."""
  assert f.shape == (H, W, 3) and f.dtype == np.uint8
  assert f.std() > 5.0
  assert len(np.unique(f.reshape(-1, 3), axis=0)) > 50


def _decode(path):
  """The frames of the video at `path`, decoded by the ffmpeg that `render` writes with."""
  # At the rendered size: imageio resizes to a multiple of 16 (360 -> 368 rows).
  argv = [render.ffmpeg_program(), "-v", "error", "-i", path, "-vf", f"scale={W}:{H}",
          "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
  out = subprocess.run(argv, capture_output=True, check=True).stdout
  return np.frombuffer(out, np.uint8).reshape(-1, H, W, 3)


def _assert_mp4(path, n_frames):
  assert os.path.getsize(path) > 1000
  with open(path, "rb") as f:
    assert f.read(8)[4:] == b"ftyp"  # an ISO media (mp4) file
  frames = _decode(path)
  assert len(frames) == n_frames
  for f in frames:
    _assert_not_blank(f)
  return frames


def test_a_frame_shows_the_robot(kangaroo):
  m, d, r = kangaroo
  _assert_not_blank(render.frame(r, m, d))
  # The same view, segmented: the robot's own geoms (not the floor's) fill part of the picture.
  r.enable_segmentation_rendering()
  try:
    seg = render.frame(r, m, d)  # (H, W, 2): object id and type of each pixel
  finally:
    r.disable_segmentation_rendering()
  geom = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
  robot = (geom >= 0) & (m.geom_bodyid[np.maximum(geom, 0)] > 0)
  assert 0.01 < robot.mean() < 0.5, robot.mean()


@pytest.mark.parametrize("writer", ["default", "imageio"])
def test_write_video_writes_an_mp4_of_the_frames(kangaroo, writer, tmp_path, monkeypatch):
  """The default writer (mediapy when installed) and imageio's (mediapy hidden)."""
  if writer == "imageio":
    monkeypatch.setitem(sys.modules, "mediapy", None)
  m, _, r = kangaroo
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  mujoco.mj_forward(m, d)
  frames = []
  for _ in range(5):  # unactuated, the robot sags: every frame differs
    frames.append(render.frame(r, m, d))
    for _ in range(40):
      mujoco.mj_step(m, d)
  path = str(tmp_path / "fall.mp4")
  render.check_video_writer()
  render.write_video(path, frames, fps=30)
  decoded = _assert_mp4(path, len(frames))
  # The video holds these frames (up to compression), in order.
  err = np.abs(decoded.astype(int) - np.stack(frames)).mean(axis=(1, 2, 3))
  assert err.max() < 8.0, err
  assert np.abs(decoded[-1].astype(int) - frames[0]).mean() > err.max()


@pytest.mark.slow
def test_the_video_flag_writes_an_mp4_of_the_walk(kangaroo, tmp_path, capsys):
  """`python -m wbc_jax.walk --video out.mp4` on a 0.2 s walk (the compile takes most of its
  ~15 s on a CPU; `python -m train.replay --video` takes ~25 s for the same)."""
  path = str(tmp_path / "walk.mp4")
  assert walk.main(["--robot", "kangaroo", "--seconds", "0.2", "--json", "--video", path]) == 0
  out = json.loads(capsys.readouterr().out)
  assert out["video"] == path and not out["fell"]
  every = max(1, int(round(1 / (30 * walking.CTRL_DT))))  # a frame every `every` control steps
  steps = int(round(out["time_survived_s"] / walking.CTRL_DT))
  _assert_mp4(path, math.ceil(steps / every))
