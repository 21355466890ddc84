"""`benchmarks/menagerie_wheel.py`: the trimmed Menagerie wheel keeps the robots asked for, the
package's code and metadata, and a RECORD whose hashes match its files."""

import base64
import hashlib
import importlib.util
import pathlib
import zipfile

import pytest

_PATH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "menagerie_wheel.py"
spec = importlib.util.spec_from_file_location("menagerie_wheel", _PATH)
menagerie_wheel = importlib.util.module_from_spec(spec)
spec.loader.exec_module(menagerie_wheel)

PKG = menagerie_wheel.PACKAGE
ASSETS = menagerie_wheel.ASSETS


@pytest.fixture
def wheel(tmp_path):
  path = tmp_path / f"{PKG}-0.4.0-py3-none-any.whl"
  files = {
      f"{PKG}/__init__.py": b"def asset_path(): ...\n",
      f"{ASSETS}booster_t1/scene.xml": b"<mujoco/>",
      f"{ASSETS}booster_t1/assets/a.stl": b"x" * 1000,
      f"{ASSETS}unitree_h1/scene.xml": b"<mujoco/>",
      f"{ASSETS}robotis_op3/body.stl": b"y" * 5000,
      f"{PKG}/mujoco/playground/assets/mujoco_playground/x.xml": b"<mujoco/>",
      f"{PKG}-0.4.0.dist-info/METADATA": b"Name: x\n",
      f"{PKG}-0.4.0.dist-info/RECORD": b"stale\n",
  }
  with zipfile.ZipFile(path, "w") as z:
    for name, data in files.items():
      z.writestr(name, data)
  return path


def test_keeps_only_the_robots_asked_for_with_a_matching_record(wheel, tmp_path):
  out = menagerie_wheel.trim(str(wheel), ["booster_t1"], str(tmp_path / "out"))
  with zipfile.ZipFile(out) as z:
    names = set(z.namelist())
    assert names == {f"{PKG}/__init__.py", f"{ASSETS}booster_t1/scene.xml",
                     f"{ASSETS}booster_t1/assets/a.stl", f"{PKG}-0.4.0.dist-info/METADATA",
                     f"{PKG}-0.4.0.dist-info/RECORD"}
    record = z.read(f"{PKG}-0.4.0.dist-info/RECORD").decode().splitlines()
    rows = {line.split(",")[0]: line.split(",")[1:] for line in record}
    assert set(rows) == names
    for name, (digest, size) in rows.items():
      if name.endswith("RECORD"):
        continue
      data = z.read(name)
      want = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
      assert digest == f"sha256={want}" and int(size) == len(data), name


def test_an_unknown_robot_is_a_one_line_error(wheel, tmp_path):
  with pytest.raises(SystemExit, match="unknown robot"):
    menagerie_wheel.trim(str(wheel), ["booster_t2"], str(tmp_path / "out"))
