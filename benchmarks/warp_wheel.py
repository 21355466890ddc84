"""The `warp-lang` wheel in parts small enough to travel to a GPU machine one part per command.

    python benchmarks/warp_wheel.py split WHEEL --out .warp_parts [--sizes 19,60]
    python benchmarks/warp_wheel.py install DIR [DIR ...] --target SITE

`split` compresses the wheel's files (xz at its highest preset) without the CPU-only
`warp-clang.so` (Warp runs without it, its CPU kernels disabled), and cuts the stream into
numbered folders `OUT/0`, `OUT/1`, ... of at most the given MiB each (the last takes the rest).
`install` joins the parts found in the DIRs (in their numbered order), checks the stream's
SHA-256, and unpacks the package into SITE (a `pip --target` folder), e.g. on a machine that
received the parts over several commands and kept them in one folder.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import lzma
import os
import sys
import tarfile
import zipfile

LEFT_OUT = ("warp/bin/warp-clang.so",)


def split(wheel: str, out: str, sizes) -> None:
  buf = io.BytesIO()
  with zipfile.ZipFile(wheel) as z, tarfile.open(fileobj=buf, mode="w") as tar:
    for info in z.infolist():
      if info.is_dir() or info.filename in LEFT_OUT:
        continue
      data = z.read(info)
      t = tarfile.TarInfo(info.filename)
      t.size = len(data)
      t.mode = 0o755 if info.filename.endswith(".so") else 0o644
      tar.addfile(t, io.BytesIO(data))
  blob = lzma.compress(buf.getvalue(), preset=9 | lzma.PRESET_EXTREME)
  digest = hashlib.sha256(blob).hexdigest()
  pos, k = 0, 0
  while pos < len(blob):
    size = int(sizes[k] * 2**20) if k < len(sizes) else len(blob)
    part = os.path.join(out, str(k))
    os.makedirs(part, exist_ok=True)
    with open(os.path.join(part, f"warp.tar.xz.{k:02d}"), "wb") as f:
      f.write(blob[pos:pos + size])
    print(f"{part}: {min(size, len(blob) - pos) / 2**20:.1f} MiB")
    pos, k = pos + size, k + 1
  with open(os.path.join(out, "0", "warp.json"), "w") as f:
    json.dump({"wheel": os.path.basename(wheel), "sha256": digest, "parts": k,
               "bytes": len(blob)}, f)
  print(f"{k} parts, {len(blob) / 2**20:.1f} MiB in all, sha256 {digest[:16]}")


def install(dirs, target: str) -> None:
  chunks, meta = {}, None
  for d in dirs:
    for name in os.listdir(d):
      path = os.path.join(d, name)
      if name.startswith("warp.tar.xz."):
        chunks[int(name.rsplit(".", 1)[1])] = path
      elif name == "warp.json":
        meta = json.load(open(path))
  if meta is None:
    raise SystemExit("error: no warp.json among the parts (part 0 holds it)")
  missing = [k for k in range(meta["parts"]) if k not in chunks]
  if missing:
    raise SystemExit(f"error: parts {missing} of {meta['parts']} are missing")
  blob = b"".join(open(chunks[k], "rb").read() for k in range(meta["parts"]))
  if hashlib.sha256(blob).hexdigest() != meta["sha256"]:
    raise SystemExit("error: the joined parts do not match the recorded SHA-256")
  os.makedirs(target, exist_ok=True)
  with tarfile.open(fileobj=io.BytesIO(lzma.decompress(blob))) as tar:
    tar.extractall(target, filter="data")
  print(f"installed {meta['wheel']} into {target} (without {', '.join(LEFT_OUT)})")


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  sub = ap.add_subparsers(dest="cmd", required=True)
  s = sub.add_parser("split")
  s.add_argument("wheel")
  s.add_argument("--out", default=".warp_parts")
  s.add_argument("--sizes", default="19,60", help="MiB of each part but the last, comma list")
  i = sub.add_parser("install")
  i.add_argument("dirs", nargs="+")
  i.add_argument("--target", required=True)
  args = ap.parse_args(argv)
  if args.cmd == "split":
    if not os.path.isfile(args.wheel):
      raise SystemExit(f"error: no wheel at {args.wheel}")
    try:
      sizes = [float(x) for x in args.sizes.split(",") if x]
    except ValueError:
      raise SystemExit(f"error: --sizes takes MiB as numbers, got {args.sizes!r}") from None
    if not sizes or min(sizes) <= 0:
      raise SystemExit("error: --sizes must be positive")
    split(args.wheel, args.out, sizes)
  else:
    install(args.dirs, args.target)
  return 0


if __name__ == "__main__":
  sys.exit(main())
