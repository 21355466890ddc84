"""`benchmarks/warp_wheel.py`: the wheel's files survive the split into parts and the install from
them, without the CPU-only library; a missing or damaged part is a one-line error. And
`benchmarks/physics_backends.py` rejects an unknown implementation before anything compiles."""

import importlib.util
import os
import pathlib
import shutil
import sys
import zipfile

import pytest

_BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name):
  spec = importlib.util.spec_from_file_location(name, _BENCH / f"{name}.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


warp_wheel = _load("warp_wheel")

FILES = {
    "warp/__init__.py": b"version = '0'\n",
    "warp/bin/warp.so": os.urandom(300_000),  # incompressible: the parts take every byte
    "warp/bin/warp-clang.so": b"c" * 1000,
    "warp_lang-0.dist-info/METADATA": b"Name: warp-lang\n",
}


@pytest.fixture
def parts(tmp_path):
  wheel = tmp_path / "warp_lang-0-py3-none-any.whl"
  with zipfile.ZipFile(wheel, "w") as z:
    for name, data in FILES.items():
      z.writestr(name, data)
  out = tmp_path / "parts"
  warp_wheel.split(str(wheel), str(out), [0.1, 0.1])  # MiB: 3 parts of a ~0.29 MiB stream
  return out


def test_split_then_install_gives_the_wheels_files_but_the_cpu_library(parts, tmp_path):
  assert sorted(os.listdir(parts)) == ["0", "1", "2"]
  store = tmp_path / "store"  # the parts as a machine keeps them, gathered from three commands
  store.mkdir()
  for k in ("0", "1", "2"):
    for f in os.listdir(parts / k):
      shutil.copy(parts / k / f, store / f)
  site = tmp_path / "site"
  warp_wheel.install([str(store)], str(site))
  for name, data in FILES.items():
    path = site / name
    if name.endswith("warp-clang.so"):
      assert not path.exists()
    else:
      assert path.read_bytes() == data, name
  # The parts may also stay in their own folders.
  warp_wheel.install([str(parts / k) for k in ("2", "0", "1")], str(tmp_path / "site2"))
  assert (tmp_path / "site2" / "warp/bin/warp.so").read_bytes() == FILES["warp/bin/warp.so"]


def test_a_missing_or_damaged_part_is_a_one_line_error(parts, tmp_path):
  with pytest.raises(SystemExit, match=r"parts \[1\] of 3 are missing"):
    warp_wheel.install([str(parts / "0"), str(parts / "2")], str(tmp_path / "site"))
  chunk = parts / "1" / "warp.tar.xz.01"
  data = bytearray(chunk.read_bytes())
  data[100] ^= 0xFF
  chunk.write_bytes(bytes(data))
  with pytest.raises(SystemExit, match="SHA-256"):
    warp_wheel.install([str(parts / k) for k in ("0", "1", "2")], str(tmp_path / "site"))
  with pytest.raises(SystemExit, match="no warp.json"):
    warp_wheel.install([str(parts / "1")], str(tmp_path / "site"))


def test_physics_backends_rejects_an_unknown_implementation_before_compiling(capsys):
  sys.path.insert(0, str(_BENCH.parent))
  physics_backends = _load("physics_backends")
  with pytest.raises(SystemExit, match="--impl takes jax, warp"):
    physics_backends.main(["--impl", "jax,mujoco_c", "--batch", "4"])
  with pytest.raises(SystemExit, match="at least 1"):
    physics_backends.main(["--batch", "0"])
  import jax  # pylint: disable=g-import-not-at-top
  if jax.default_backend() == "cpu":  # the Warp rows then say why they do not run
    why = physics_backends.warp_unavailable()
    assert why in ("warp-lang is not installed",
                   "MuJoCo Warp runs on a CUDA GPU; this backend is cpu"), why
