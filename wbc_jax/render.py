"""Offscreen frames of a walking robot and an mp4 writer (the notebook extra's libraries).

    r = render.renderer(m)                                 # needs offscreen GL (MUJOCO_GL=egl)
    frames = [render.frame(r, m, d) for d in states]
    render.write_video("out.mp4", frames, fps=30)
"""

from __future__ import annotations

import mujoco

_INSTALL = "pip install -e '.[notebook]'"


def renderer(m: mujoco.MjModel) -> mujoco.Renderer:
  """A 480 x 360 offscreen renderer of `m`.

  Raises:
    RuntimeError: no offscreen GL context could be made.
  """
  try:
    return mujoco.Renderer(m, height=360, width=480)
  except Exception as e:  # no GL
    raise RuntimeError(f"video needs offscreen rendering (try MUJOCO_GL=egl): {e}") from e


def frame(renderer: mujoco.Renderer, m: mujoco.MjModel, d: mujoco.MjData):
  """One (360, 480, 3) uint8 frame of `d`, from a camera that follows the base."""
  del m  # the renderer holds the model
  cam = mujoco.MjvCamera()
  cam.type = mujoco.mjtCamera.mjCAMERA_FREE
  cam.lookat[:] = [d.qpos[0], d.qpos[1], 0.5 * d.qpos[2]]
  cam.distance, cam.azimuth, cam.elevation = 4.0 * d.qpos[2], 120.0, -15.0
  renderer.update_scene(d, camera=cam)
  return renderer.render().copy()


def check_video_writer() -> None:
  """Raises RuntimeError (one line) unless `write_video` has a way to write: mediapy with an
  ffmpeg program, or imageio with the ffmpeg binary that imageio-ffmpeg bundles."""
  _writer()


def _writer():
  try:
    import mediapy  # pylint: disable=g-import-not-at-top
  except ImportError:
    mediapy = None
  if mediapy is not None and mediapy.video_is_available():
    return lambda path, frames, fps: mediapy.write_video(path, frames, fps=fps)
  try:
    import imageio.v2 as imageio  # pylint: disable=g-import-not-at-top
    import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
    imageio_ffmpeg.get_ffmpeg_exe()  # RuntimeError when it has no binary for this platform
  except (ImportError, RuntimeError) as e:
    raise RuntimeError("writing a video needs mediapy and ffmpeg, or imageio with "
                       f"imageio-ffmpeg: {_INSTALL}") from e
  return lambda path, frames, fps: imageio.mimwrite(path, frames, fps=fps)


def write_video(path, frames, fps=30) -> None:
  """Writes `frames` ((H, W, 3) uint8 each) as a video at `path`.

  With mediapy when it is installed and finds an ffmpeg program (`mediapy.video_is_available`);
  otherwise with imageio and the ffmpeg binary that imageio-ffmpeg bundles.

  Raises:
    RuntimeError: neither is usable (see `check_video_writer`).
  """
  _writer()(path, frames, fps)
