"""Traced training programs kept on disk (`jax.export`), so that a warm start skips tracing.

JAX's persistent compilation cache spares a second run XLA's compile, but not the tracing and
lowering before it: every run traces the env (MJX, the planner, both QPs) into a jaxpr and lowers
it to StableHLO, and that was most of a warm start (docs/results.md, "Training: time to the first
update"). `Program` keeps a jitted function's exported StableHLO for one set of argument shapes in
a folder beside the compilation cache: the first run traces, exports and saves it; a later run
with the same fingerprint loads it and compiles it, which the persistent cache then answers.
Beside it, the compiled executable is kept too (`jax.experimental.serialize_executable`, keyed
also by the compiler options, `XLA_FLAGS`, the backend's version and the host CPU): a later run
loads it directly, without lowering the kept program or computing, reading and decompressing
the persistent cache's entry.

The fingerprint (`fingerprint`) covers what the traced program depends on: the source of this
project's packages, the versions of JAX, jaxlib, MuJoCo and MJX, the backend and device kind,
JAX's precision flags, the run's config (but the fields that only the host's loop reads,
`HOST_ONLY`), the env's class and its own config, the robot (its compiled MuJoCo model and its
metadata),
and the arguments' tree and shapes. Anything that cannot be exported, saved or loaded falls back
to tracing as usual, logged once per program. `--compile-cache off` (no persistent cache) or
`MJX_DCM_KEEP_TRACES=0` keeps none.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import pathlib
import pickle
import platform
import tempfile
import threading
from typing import Any, Callable, Dict, Optional, Sequence

import jax
from jax import export
from jax.experimental import serialize_executable

log = logging.getLogger(__name__)

PACKAGES = ("train", "wbc_jax", "mjx_dcm", "robots")
ENV_SWITCH = "MJX_DCM_KEEP_TRACES"  # "0": keep no traced programs
SUFFIX = ".jaxexport"
# The fused QP kernel's Triton call has no compatibility guarantee across JAX versions; a kept
# program is only loaded by the same versions (`fingerprint`), so it needs none.
DISABLED_CHECKS = (export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton"),)
# Saved programs kept per folder (the most recently used); each holds one program's StableHLO.
MAX_FILES = 64
# Compiled executables kept per folder (the most recently used; each a few to tens of MB).
EXECUTABLE_SUFFIX = ".jaxexec"
MAX_EXECUTABLES = 16


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
  """SHA-256 of every Python file of this project's packages (path and content)."""
  root = pathlib.Path(__file__).resolve().parent.parent
  h = hashlib.sha256()
  for pkg in PACKAGES:
    for path in sorted((root / pkg).rglob("*.py")):
      h.update(str(path.relative_to(root)).encode())
      h.update(path.read_bytes())
  return h.hexdigest()


def _versions() -> str:
  import jaxlib  # pylint: disable=import-outside-toplevel
  import mujoco  # pylint: disable=import-outside-toplevel
  try:
    from mujoco import mjx  # pylint: disable=import-outside-toplevel
    mjx_version = getattr(mjx, "__version__", "")
  except ImportError:
    mjx_version = ""
  device = jax.devices()[0]
  return "|".join([jax.__version__, jaxlib.__version__, mujoco.__version__, mjx_version,
                   jax.default_backend(), device.device_kind, str(jax.config.jax_enable_x64),
                   str(jax.config.jax_default_matmul_precision)])


def robot_digest(env) -> str:
  """SHA-256 of the env's robot: its compiled MuJoCo model and its metadata ("" if none).

  Raises:
    pickle.PicklingError, TypeError, ...: the robot does not pickle (`run_key` then keeps none).
  """
  robot = getattr(getattr(env, "unwrapped", env), "robot", None)
  if robot is None:
    return ""
  return hashlib.sha256(pickle.dumps(robot)).hexdigest()


def env_digest(env) -> str:
  """SHA-256 of what the env's programs are built from beside the run's config: the env's class
  (and its wrapper's), its `config` and `residual`, and its robot (`robot_digest`).

  Raises:
    ValueError: the env has no `config`, so that two differently built envs of one class could
      not be told apart (`run_key` then keeps none).
    pickle.PicklingError, TypeError, ...: the config or the robot does not pickle (likewise).
  """
  inner = getattr(env, "unwrapped", env)
  if not hasattr(inner, "config"):
    raise ValueError(f"{type(inner).__name__} has no config")
  parts = (type(env).__module__, type(env).__qualname__, type(inner).__module__,
           type(inner).__qualname__, inner.config, getattr(inner, "residual", None))
  return hashlib.sha256(pickle.dumps(parts) + robot_digest(env).encode()).hexdigest()


# Config fields that only the host's loop reads (when to stop, evaluate and checkpoint, and the
# seed of the PRNG keys, which every program takes as an argument): runs that differ in these
# alone (another seed, a longer run) share their traced programs.
HOST_ONLY = ("seed", "num_timesteps", "num_evals", "checkpoint_every", "keep_checkpoints")


def run_key(config: Any, env) -> Optional[str]:
  """`fingerprint` of a run with `config` (a dict; its `HOST_ONLY` fields left out) on `env`
  (`env_digest`); None (keep no programs) while `folder` is None or the env cannot be
  fingerprinted (logged)."""
  if folder() is None:
    return None
  config = {k: v for k, v in config.items() if k not in HOST_ONLY}
  try:
    return fingerprint(config, env_digest(env))
  except Exception as e:  # pylint: disable=broad-except  (trace as usual)
    log.warning("traced programs are not kept for this env (%s: %s)", type(e).__name__, e)
    return None


def fingerprint(*parts: Any) -> str:
  """The key of a run's programs: sources, versions, device, and `parts` (e.g. the config dict
  and `robot_digest`), each by its `repr`."""
  h = hashlib.sha256()
  for part in (source_digest(), _versions(), *parts):
    h.update(repr(part).encode())
    h.update(b"\0")
  return h.hexdigest()


def _signature(args) -> str:
  """The arguments' tree (by its pickle: node data such as MJX's static arrays print with their
  addresses) and their shapes, dtypes and weak types."""
  leaves, tree = jax.tree.flatten(args)
  avals = [(tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves]
  return repr((hashlib.sha256(pickle.dumps(tree)).hexdigest(), avals))


class Program:
  """The program of jitted `fn` for arguments shaped as `args`, to compile (with XLA's
  `compiler_options`, e.g. `{"xla_gpu_autotune_level": 0}`, if given). `donate_argnums` are
  the arguments that the compiled program takes as donated; they must be those that `fn` (a
  `jax.jit` with them as its `donate_argnums`) donates.

  Attributes:
    loaded: True if the program came from `folder` (no tracing ran).
    executable_loaded: True if its compiled executable came from `folder` too (no lowering,
      and no compile or compilation-cache lookup, ran).
  """

  def __init__(self, fn: Callable, args: Sequence[Any], name: str,
               folder: Optional[str], key: Optional[str],
               compiler_options: Optional[Dict[str, Any]] = None,
               donate_argnums: Sequence[int] = ()):
    self._fn, self._args, self.name = fn, tuple(args), name
    # The donated arguments' leaves, in the flat argument list of the kept program.
    sizes = [len(jax.tree.leaves(a)) for a in self._args]
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    self._donate = tuple(starts[i] + j for i in sorted(set(donate_argnums))
                         for j in range(sizes[i]))
    self._compiler_options = dict(compiler_options or {}) or None
    self._exported = None
    self._out_shape = None
    self.loaded = False
    self._in_tree = jax.tree.structure(self._args)
    self._folder, self._digest = None, None
    self.executable_loaded = False
    if folder is not None and key is not None:
      try:
        self._exported, self._out_tree = self._load_or_export(folder, key)
      except Exception as e:  # pylint: disable=broad-except  (any failure: trace as usual)
        log.warning("%s: traced as usual, not kept on disk (%s: %s)", name, type(e).__name__,
                    str(e).splitlines()[0] if str(e) else "")
        self._exported = None

  @property
  def out_shape(self):
    """The outputs' tree of `jax.ShapeDtypeStruct` (from the kept program, else traced once)."""
    if self._out_shape is None:
      if self._exported is not None:
        self._out_shape = jax.tree.unflatten(self._out_tree, [
            jax.ShapeDtypeStruct(a.shape, a.dtype) for a in self._exported.out_avals])
      else:
        self._out_shape = jax.eval_shape(self._fn, *self._args)
    return self._out_shape

  def _load_or_export(self, folder: str, key: str):
    digest = hashlib.sha256((key + _signature(self._args)).encode()).hexdigest()[:32]
    self._folder, self._digest = folder, digest
    path = os.path.join(folder, f"{self.name}-{digest}{SUFFIX}")
    if os.path.exists(path):
      with open(path, "rb") as f:
        blob = pickle.load(f)
      exported = export.deserialize(blob["exported"])
      os.utime(path)  # most recently used
      self.loaded = True
      return exported, blob["out_tree"]
    in_tree, fn = self._in_tree, self._fn
    out_tree = []

    def flat(*leaves):
      out = fn(*jax.tree.unflatten(in_tree, leaves))
      out_leaves, tree = jax.tree.flatten(out)
      out_tree.append(tree)
      return out_leaves

    exported = export.export(jax.jit(flat), disabled_checks=DISABLED_CHECKS)(
        *jax.tree.leaves(self._args))
    # The tree as a later run unpickles it (its node data's pickle can change in a round trip),
    # so that programs whose arguments are these outputs get the same signature now and then.
    tree = pickle.loads(pickle.dumps(out_tree[0]))
    blob = {"exported": exported.serialize(), "out_tree": tree}
    os.makedirs(folder, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=folder, suffix=".tmp", delete=False) as f:
      pickle.dump(blob, f)
    os.replace(f.name, path)
    _prune(folder)
    return exported, tree

  def compile(self) -> Callable:
    """The compiled program: `(*args) -> outputs`, trees as `fn`'s."""
    compiled = self._load_executable() if self._exported is not None else None
    if compiled is None and self._exported is not None:
      try:
        exported = self._exported

        def program(*leaves):
          return exported.call(*leaves)

        # Named as the traced function, so that its compilation cache entry is too.
        program.__name__ = program.__qualname__ = self.name
        _cache_hits.hit = False
        compiled = jax.jit(program, donate_argnums=self._donate).lower(
            *jax.tree.leaves(self._args)).compile(compiler_options=self._compiler_options)
        # Only a program that XLA compiled here is kept: one that the compilation cache answered
        # does not serialize whole again on every backend (XLA's CPU one leaves out its code).
        if not _cache_hits.hit:
          self._save_executable(compiled)
      except Exception as e:  # pylint: disable=broad-except  (trace as usual)
        log.warning("%s: the kept program did not compile, traced as usual (%s)", self.name,
                    type(e).__name__)
        self._exported = None
        self.loaded = False
    if self._exported is None:
      return self._fn.lower(*self._args).compile(compiler_options=self._compiler_options)
    out_tree = self._out_tree

    def call(*args):
      return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(args)))

    return call

  # The compiled executable, kept beside the traced program -----------------------------------
  def _executable_path(self) -> Optional[str]:
    """Where the compiled executable of this program, for these options, XLA flags, backend
    (its driver's version) and host CPU, is kept; None without a folder."""
    if self._folder is None or self._digest is None:
      return None
    parts = (self._digest, sorted((self._compiler_options or {}).items()),
             os.environ.get("XLA_FLAGS", ""), jax.devices()[0].client.platform_version,
             _host_cpu())
    if self._donate:
      parts += (self._donate,)
    digest = hashlib.sha256(repr(parts).encode()).hexdigest()[:32]
    return os.path.join(self._folder, f"{self.name}-{digest}{EXECUTABLE_SUFFIX}")

  def _load_executable(self):
    """The kept executable (`jax.experimental.serialize_executable`), or None: loading it skips
    the kept program's lowering and the compilation cache's key, read and decompression."""
    path = self._executable_path()
    if path is None or not os.path.exists(path):
      return None
    try:
      with open(path, "rb") as f:
        blob = pickle.load(f)
      compiled = serialize_executable.deserialize_and_load(
          blob["payload"], blob["in_tree"], blob["out_tree"])
      os.utime(path)  # most recently used
      self.executable_loaded = True
      return compiled
    except Exception as e:  # pylint: disable=broad-except  (compile as usual)
      log.warning("%s: the kept executable did not load, compiled as usual (%s)", self.name,
                  type(e).__name__)
      pathlib.Path(path).unlink(missing_ok=True)  # warned once, not at every later start
      return None

  def _save_executable(self, compiled):
    path = self._executable_path()
    if path is None:
      return
    try:
      payload, in_tree, out_tree = serialize_executable.serialize(compiled)
      with tempfile.NamedTemporaryFile(dir=self._folder, suffix=".tmp", delete=False) as f:
        pickle.dump({"payload": payload, "in_tree": in_tree, "out_tree": out_tree}, f)
      os.replace(f.name, path)
      _prune(self._folder, EXECUTABLE_SUFFIX, MAX_EXECUTABLES)
    except Exception as e:  # pylint: disable=broad-except  (the persistent cache still has it)
      log.warning("%s: the executable is not kept (%s: %s)", self.name, type(e).__name__,
                  str(e).splitlines()[0] if str(e) else "")


class _CacheHits(threading.local):
  """Per thread: the persistent compilation cache answered a compile since `hit` was last
  cleared (JAX records the hit in the compiling thread)."""
  hit = False


_cache_hits = _CacheHits()


def _on_event(event: str, **_):
  if event == "/jax/compilation_cache/cache_hits":
    _cache_hits.hit = True


jax.monitoring.register_event_listener(_on_event)


@functools.lru_cache(maxsize=1)
def _host_cpu() -> str:
  """The host CPU's model and instruction-set flags: XLA's CPU code is built for the host's
  instruction set, so an executable kept in a folder that several machines share is only loaded
  by a machine of the same kind."""
  try:
    with open("/proc/cpuinfo") as f:
      lines = [l for l in f.read().splitlines() if l.startswith(("model name", "flags"))]
    return hashlib.sha256("\n".join(sorted(set(lines))).encode()).hexdigest()
  except OSError:
    return f"{platform.machine()}|{platform.processor()}"


def _prune(folder: str, suffix: str = SUFFIX, keep: int = MAX_FILES):
  """Keeps the `keep` most recently used files ending in `suffix` in `folder`."""
  files = sorted(pathlib.Path(folder).glob(f"*{suffix}"), key=lambda p: p.stat().st_mtime,
                 reverse=True)
  for p in files[keep:]:
    p.unlink(missing_ok=True)


def folder() -> Optional[str]:
  """The programs' folder beside JAX's persistent compilation cache; None while that cache is off
  or `$MJX_DCM_KEEP_TRACES` is 0 (every run then traces, as JAX alone does)."""
  if os.environ.get(ENV_SWITCH, "1") == "0":
    return None
  if not jax.config.jax_enable_compilation_cache or not jax.config.jax_compilation_cache_dir:
    return None
  return os.path.join(jax.config.jax_compilation_cache_dir, "traces")
