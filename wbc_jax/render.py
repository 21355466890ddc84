"""Offscreen frames of a walking robot and an mp4 writer (the notebook extra's libraries).

    r = render.renderer(m)                                 # needs offscreen GL (MUJOCO_GL=egl)
    frames = [render.frame(r, m, d) for d in states]
    render.write_video("out.mp4", frames, fps=30)
"""

from __future__ import annotations

import shutil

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
  """Raises RuntimeError (one line) unless `write_video` has a way to write: an ffmpeg program
  (on PATH, or the binary that imageio-ffmpeg bundles) and mediapy or imageio to drive it."""
  _writer()


def ffmpeg_program() -> str | None:
  """The ffmpeg on PATH, else the binary that imageio-ffmpeg bundles; None when neither exists."""
  path = shutil.which("ffmpeg")
  if path:
    return path
  try:
    import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
    return imageio_ffmpeg.get_ffmpeg_exe()  # RuntimeError when it has no binary here
  except (ImportError, RuntimeError, OSError):
    return None


def _writer():
  needs = "writing a video needs mediapy and ffmpeg, or imageio with imageio-ffmpeg"
  program = ffmpeg_program()
  if program is None:
    raise RuntimeError(f"{needs} (no ffmpeg on PATH, and imageio-ffmpeg is not installed or has "
                       f"no binary for this platform): {_INSTALL}")
  try:
    import mediapy  # pylint: disable=g-import-not-at-top
  except ImportError:
    mediapy = None
  if mediapy is not None:

    def write(path, frames, fps):
      if not mediapy.video_is_available():  # no ffmpeg on PATH: imageio-ffmpeg's binary
        mediapy.set_ffmpeg(program)
      mediapy.write_video(path, frames, fps=fps)

    return write
  try:
    import imageio.v2 as imageio  # pylint: disable=g-import-not-at-top
    import imageio_ffmpeg  # pylint: disable=g-import-not-at-top,unused-import
  except ImportError:
    raise RuntimeError(f"{needs} (ffmpeg is at {program}, but neither mediapy nor imageio with "
                       f"imageio-ffmpeg is installed): {_INSTALL}") from None
  return lambda path, frames, fps: imageio.mimwrite(path, frames, fps=fps)


def write_video(path, frames, fps=30) -> None:
  """Writes `frames` ((H, W, 3) uint8 each) as a video at `path`.

  With mediapy when it is installed, else with imageio; either runs `ffmpeg_program()`: the
  ffmpeg on PATH, or the binary that imageio-ffmpeg bundles when there is none.

  Raises:
    RuntimeError: neither is usable (see `check_video_writer`).
  """
  _writer()(path, frames, fps)
