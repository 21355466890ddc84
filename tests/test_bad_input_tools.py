"""The evaluation, replay and walking tools on bad input: one-line errors before anything runs.

Each case of `MATRIX` calls a CLI's `main(argv)` in-process and checks the line it exits with.
`no_compiles` makes every jit, env construction and simulation loop fail the test, so a case that
reached one would show here; each case costs well under a second.
"""

import io
import json
import logging
import os
import subprocess
import sys
import types

import jax
import numpy as np
import pytest

from train import config as config_lib
from train import evaluate
from train import export as export_lib
from train import replay
from train import run
from train.envs import biped
from train.envs import randomize
from wbc_jax import mjx_import
from wbc_jax import render
from wbc_jax import walk
from wbc_jax import walking

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BETA = "beta (β, the randomization strength) must be a finite number in [0, 2), got "
SECONDS = "--seconds must be a finite number >= 0.005 (one control period), got "

CLIS = {"evaluate": evaluate.main, "replay": replay.main, "walk": walk.main, "run": run.main}
BASE_ARGV = {"evaluate": [], "replay": ["--policy", "base"], "walk": ["--robot", "kangaroo"],
             "run": ["--robot", "kangaroo", "--out", "{out}", "--compile-cache", "off"]}

# (row, cli, flags, the exit line). {missing}: no such folder; {empty}: an empty folder; {run}: a
# folder holding only a run's config.json (no export/); {out}: a fresh folder.
MATRIX = [
    # 1. β outside [0, 2), where a Table I scale factor 1 + β·lo reaches 0.
    (1, "evaluate", ["--beta", "100"], BETA + "100.0 (at β = 2 the scale factor 1 + β·lo of "
                                       "frictionloss, damping, floor_friction reaches 0)"),
    (1, "evaluate", ["--beta", "2"], BETA + "2.0"),
    (1, "evaluate", ["--beta", "-0.5"], BETA + "-0.5"),
    (1, "evaluate", ["--beta", "nan"], BETA + "nan"),
    (1, "evaluate", ["--beta", "inf"], BETA + "inf"),
    (1, "replay", ["--beta", "100"], BETA + "100.0"),
    (1, "run", ["--beta", "100"], "error: env.beta=100.0: " + BETA + "100.0"),
    (1, "run", ["--set", "env.beta=-1"], "error: env.beta='-1': " + BETA + "-1.0"),
    (1, "run", ["--set", "env.randomization.mass=-1.25,0.5"],
     "must be a finite number in [0, 0.8), got 1.0 (at β = 0.8 the scale factor 1 + β·lo of "
     "mass reaches 0)"),
    # 2. Counts and durations below one.
    (2, "evaluate", ["--episodes", "0"], "error: --episodes must be at least 1, got 0"),
    (2, "evaluate", ["--episodes", "-3"], "error: --episodes must be at least 1, got -3"),
    (2, "evaluate", ["--seconds", "0"], "error: " + SECONDS + "0.0"),
    (2, "evaluate", ["--seconds", "0.001"], "error: " + SECONDS + "0.001"),
    (2, "evaluate", ["--seconds", "inf"], "error: " + SECONDS + "inf"),
    (2, "replay", ["--episodes", "0"], "error: --episodes must be at least 1, got 0"),
    (2, "replay", ["--seconds", "nan"], "error: " + SECONDS + "nan"),
    (2, "walk", ["--seconds", "0"], "error: " + SECONDS + "0.0"),
    # 3. Commands that are not finite numbers.
    (3, "walk", ["--command", "nan,0,0"],
     "error: command 'nan,0,0': each of VX,VY,WZ must be a finite number, got 'nan'"),
    (3, "walk", ["--command", "0.2,0,0;2:0,inf,0"],
     "error: command '0,inf,0': each of VX,VY,WZ must be a finite number, got 'inf'"),
    (3, "walk", ["--command", "0.2,0,0;nan:0,0,0.2"],
     "error: command segment 'nan:0,0,0.2': the start time must be a finite number, got 'nan'"),
    (3, "walk", ["--command", "0.2,x,0"],
     "error: command '0.2,x,0': each of VX,VY,WZ must be a finite number, got 'x'"),
    (3, "run", ["--set", "env.command_fraction=1.5,0.5,0.5"],
     "EnvConfig.command_fraction must be three shares in [0, 1] (of the robot's max vx, vy, wz), "
     "got (1.5, 0.5, 0.5)"),
    # 4. A negative duration for the walking CLI.
    (4, "walk", ["--seconds", "-1"], "error: " + SECONDS + "-1.0"),
    (4, "walk", ["--seconds", "nan"], "error: " + SECONDS + "nan"),
    # 7. Folders without an exported policy.
    (7, "replay", ["--policy", "{run}"],
     "error: --policy: no exported policy in '{run}': looked for config.json and params.msgpack "
     "in '{run}' and in '{run}/export' (train.run writes them to DIR/export/)"),
    (7, "replay", ["--policy", "{empty}"], "error: --policy: no exported policy in '{empty}'"),
    (7, "evaluate", ["--checkpoint", "{missing}"], "error: --checkpoint: '{missing}' is not a "
                                                   "directory"),
    (7, "evaluate", ["--checkpoint", "{empty}"],
     "error: --checkpoint: no exported policy in '{empty}': looked for config.json and "
     "params.msgpack in '{empty}' and in '{empty}/export'"),
    (7, "evaluate", ["--checkpoint", "{run}"],
     "error: --checkpoint: no exported policy in '{run}'"),
]


def _fail(*args, **kwargs):
  raise AssertionError("a bad-input case reached a compile, an env or a simulation")


@pytest.fixture
def no_compiles(monkeypatch):
  """Every jit, env construction and walking loop fails the test."""
  monkeypatch.setattr(jax, "jit", _fail)
  monkeypatch.setattr(biped, "BipedEnv", _fail)
  monkeypatch.setattr(walking, "run_mujoco", _fail)
  monkeypatch.setattr(walking, "run_mjx", _fail)


@pytest.fixture
def folders(tmp_path):
  empty = tmp_path / "empty"
  empty.mkdir()
  run_dir = tmp_path / "run"
  run_dir.mkdir()
  (run_dir / "config.json").write_text(json.dumps({"robot": "kangaroo", "method": "bor"}))
  return {"missing": str(tmp_path / "missing"), "empty": str(empty), "run": str(run_dir),
          "out": str(tmp_path / "out")}


def _exit_line(main, argv) -> str:
  with pytest.raises(SystemExit) as e:
    main(argv)
  line = e.value.code
  assert isinstance(line, str), f"exited with {line!r}, not a message"
  assert line.startswith("error: ") and "\n" not in line, line
  return line


@pytest.mark.parametrize("row,cli,flags,expected", MATRIX,
                         ids=[f"{r}-{c}-{' '.join(f)}" for r, c, f, _ in MATRIX])
def test_bad_input_is_a_one_line_error(row, cli, flags, expected, folders, no_compiles):
  del row
  fill = lambda s: s.format(**folders)
  line = _exit_line(CLIS[cli], [fill(a) for a in BASE_ARGV[cli] + flags])
  assert fill(expected) in line
  assert not os.path.exists(folders["out"])  # train.run stopped before writing anything


def test_largest_allowed_beta_passes_and_the_bound_follows_the_ranges():
  r = randomize.Randomization()
  beta_max, limiting = r.max_beta
  assert beta_max == 2.0 and limiting == ("frictionloss", "damping", "floor_friction")
  below = float(np.nextafter(beta_max, 0.0))
  cfg = biped.EnvConfig(beta=below)
  assert cfg.randomization.beta == below
  for name in randomize.SCALED:  # every factor 1 + β·U(lo, hi) stays > 0 at the largest β
    lo, _ = getattr(r, name)
    assert 1 + below * lo > 0
    assert (1 + beta_max * lo <= 0) == (name in limiting)
  assert biped.EnvConfig(beta=0.0).randomization.beta == 0.0
  assert config_lib.override(biped.EnvConfig(), {"beta": "1.99"}).beta == 1.99
  # The library rejects the same values the CLIs do.
  with pytest.raises(ValueError, match=r"in \[0, 2\), got 2.0"):
    biped.EnvConfig(beta=beta_max)
  with pytest.raises(ValueError, match=r"got inf"):
    randomize.Randomization(beta=float("inf"))
  with pytest.raises(config_lib.ConfigError, match=r"env.beta=3: .*in \[0, 2\), got 3.0"):
    config_lib.override(run.default_config("kangaroo", "bor", {}), {"env.beta": 3})
  # The bound is derived from the ranges, not fixed.
  assert randomize.Randomization(mass=(-0.8, 0.5)).max_beta == (1.25, ("mass",))
  assert randomize.Randomization(beta=100.0, mass=(0.0, 0.5), frictionloss=(0.0, 0.1),
                                 damping=(0.0, 0.2), floor_friction=(0.0, 0.1),
                                 efficiency=(0.0, 0.0)).max_beta[0] == float("inf")
  with pytest.raises(ValueError, match="lo <= hi"):
    randomize.Randomization(damping=(0.2, -0.5))


def test_out_of_range_command_is_clipped_with_a_warning_naming_the_range(monkeypatch, caplog):
  """The planner clips commands to its range; the walking CLI says so before it walks."""
  ran = []

  def runner(robot, ctl, schedule, seconds, frames):
    ran.append(schedule)
    raise KeyboardInterrupt  # stop here: the warning must already be out

  monkeypatch.setattr(walking, "run_mujoco", runner)
  with caplog.at_level(logging.WARNING, logger="wbc_jax.walk"):
    with pytest.raises(KeyboardInterrupt):
      walk.main(["--robot", "kangaroo", "--command", "5,0,0;2:0.1,0,0;3:0,-9,1"])
  assert len(ran) == 1
  assert [r.getMessage() for r in caplog.records] == [
      "command 5,0,0 (from t = 0 s) is outside the planner's range (vx in [-0.2, 0.4] m/s, "
      "|vy| <= 0.2 m/s, |wz| <= 0.5 rad/s); it walks at 0.4,0,0 instead",
      "command 0,-9,1 (from t = 3 s) is outside the planner's range (vx in [-0.2, 0.4] m/s, "
      "|vy| <= 0.2 m/s, |wz| <= 0.5 rad/s); it walks at 0,-0.2,0.5 instead"]


def _no_ffmpeg(monkeypatch):
  monkeypatch.setattr(render.shutil, "which", lambda name: None)
  monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)


@pytest.mark.parametrize("cli", ["walk", "evaluate", "replay"])
def test_video_without_ffmpeg_is_a_one_line_error_before_anything_runs(cli, monkeypatch, folders,
                                                                       no_compiles):
  _no_ffmpeg(monkeypatch)
  line = _exit_line(CLIS[cli], [a.format(**folders) for a in BASE_ARGV[cli]] +
                    ["--video", os.path.join(folders["empty"], "x.mp4")])
  assert line.startswith("error: --video: writing a video needs mediapy and ffmpeg, or imageio "
                         "with imageio-ffmpeg (no ffmpeg on PATH, and imageio-ffmpeg is not "
                         "installed or has no binary for this platform)")


def test_video_writer_falls_back_to_the_bundled_ffmpeg(monkeypatch):
  """No ffmpeg on PATH: mediapy (or imageio) runs the binary that imageio-ffmpeg bundles."""
  _no_ffmpeg(monkeypatch)
  with pytest.raises(RuntimeError, match="no ffmpeg on PATH") as e:
    render.check_video_writer()
  assert "\n" not in str(e.value)
  bundled = types.ModuleType("imageio_ffmpeg")
  bundled.get_ffmpeg_exe = lambda: "/bundled/ffmpeg"
  monkeypatch.setitem(sys.modules, "imageio_ffmpeg", bundled)
  assert render.ffmpeg_program() == "/bundled/ffmpeg"
  calls = []
  mediapy = types.ModuleType("mediapy")
  mediapy.program = "ffmpeg"
  mediapy.video_is_available = lambda: mediapy.program != "ffmpeg"  # nothing on PATH
  mediapy.set_ffmpeg = lambda p: setattr(mediapy, "program", p)
  mediapy.write_video = lambda path, frames, fps: calls.append(("mediapy", mediapy.program, fps))
  monkeypatch.setitem(sys.modules, "mediapy", mediapy)
  render.check_video_writer()
  render.write_video("x.mp4", [], fps=25)
  assert calls == [("mediapy", "/bundled/ffmpeg", 25)]
  # Without mediapy: imageio, whose ffmpeg plugin finds imageio-ffmpeg's binary itself.
  imageio = types.ModuleType("imageio")
  imageio.v2 = types.ModuleType("imageio.v2")
  imageio.v2.mimwrite = lambda path, frames, fps: calls.append(("imageio", path, fps))
  monkeypatch.setitem(sys.modules, "mediapy", None)
  monkeypatch.setitem(sys.modules, "imageio", imageio)
  monkeypatch.setitem(sys.modules, "imageio.v2", imageio.v2)
  render.write_video("y.mp4", [], fps=30)
  assert calls[-1] == ("imageio", "y.mp4", 30)
  # An ffmpeg program but no library to drive it.
  monkeypatch.setitem(sys.modules, "imageio", None)
  with pytest.raises(RuntimeError, match="ffmpeg is at /bundled/ffmpeg, but neither mediapy nor "
                                         "imageio"):
    render.check_video_writer()


def test_a_run_folder_resolves_to_its_export(tmp_path):
  """A `train.run` folder holds the run's config.json beside export/; the export is what loads."""
  run_dir = tmp_path / "run"
  (run_dir / "export").mkdir(parents=True)
  (run_dir / "config.json").write_text("{}")
  for f in export_lib.EXPORT_FILES:
    (run_dir / "export" / f).write_text("")
  assert export_lib.find_export(str(run_dir)) == str(run_dir / "export")
  assert export_lib.find_export(str(run_dir / "export")) == str(run_dir / "export")


def test_warp_notice_is_logged_and_anything_else_still_printed(monkeypatch, caplog):
  out = io.StringIO()
  monkeypatch.setattr(sys, "stdout", out)
  printed = ("Failed to import warp: No module named 'warp'\n"
             "Failed to import mujoco_warp: No module named 'warp'\n"
             "something else went wrong\n")
  with caplog.at_level(logging.DEBUG, logger="wbc_jax.mjx_import"):
    mjx_import.relay(printed, warp_absent=True)
  assert out.getvalue() == "something else went wrong\n"
  assert [r.levelno for r in caplog.records] == [logging.DEBUG] * 2
  mjx_import.relay(printed, warp_absent=False)  # warp installed but broken: a real error
  assert out.getvalue().endswith(printed)


def test_help_prints_no_warp_notice():
  """`--help` of each CLI, in fresh interpreters (the notice is printed once, at import)."""
  env = {**os.environ, "JAX_PLATFORMS": "cpu"}
  procs = {m: subprocess.Popen([sys.executable, "-m", m, "--help"], cwd=REPO, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
           for m in ("train.run", "train.evaluate", "wbc_jax.walk")}
  for m, p in procs.items():
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err[-2000:]
    assert out.startswith("usage: python -m " + m), out[:200]
    assert "Failed to import" not in out + err, (out + err)[:500]
