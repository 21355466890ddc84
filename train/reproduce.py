"""Reproduce the paper's Tables III and IV and its figures, in one command that resumes.

    python -m train.reproduce --out DIR [--robots kangaroo,h1_2,bruce] [--methods resrl,il,or,bor]
        [--seeds bor=0,1,2 il=0,1,2 ... | N] [--num-timesteps N] [--episodes 100]
        [--betas 0.1,0.3,0.5,0.7] [--roughness 0.005,0.01,0.02] [--seconds 5]
        [--set key=value ...] [--compile-cache DIR|off] [--stages train,eval,tables,figures]
        [--dry-run]

Stages, in this order:

* train: ResRL, IL, OR and BOR for every robot at β = 1, each with the defaults of `train.run`
  (`train.params` for the robot and the backend; no per-robot tuning), `--num-timesteps` steps
  (default: the paper's 10k episodes of 10 s = 20 M control steps) and `--set` on top, one run a
  folder `DIR/runs/<robot>_<method>_s<seed>/`. The training curves come from its training
  episodes; `--set num_evals=11` has each run evaluate itself during training, and the curves
  then come from those evaluations (`DEFAULT_SETS`). A run whose `export/` holds at least that many
  steps is skipped; one with a saved config (and checkpoints) is resumed with `train.run --resume`;
  any other starts afresh. Runs go seed by seed (every robot and method at seed 0 first).
* eval: the seven rows of Table III (Oracle, Base and MBC scripted; ResRL, IL, OR and BOR from
  their exports) at β = 1, Table IV's MBC and BOR at every `--betas` level, and Oracle, IL and
  BOR on heightfields of every `--roughness` (m, the elevation's std), each cached as
  `DIR/evals/<robot>_<method>_s<seed>_beta<β>[_rough<r>].json`. A cached cell is evaluated
  again only when what it was measured on changed (the export's steps and parameters, the
  episode count or length, the controller settings).
* tables: `DIR/table3.md|json` and `DIR/table4.md|json`, ours beside the paper's.
* figures: `DIR/figures/*.png` (`train.figures`): training curves, torque tracking on the right
  hip pitch, DCM and foot tracking, and the uneven-terrain comparison.

The protocol of every evaluation is the paper's: `--episodes` episodes (default 100) of 5 s under
the randomization of Table I at level β, the command drawn anew every 2 s
(`EnvConfig.command_period`), an episode ending early on a fall (`‖e_ξ‖` > 0.2 m, the base
under 60% of its standing height, or a non-finite state). The episodes of a policy trained with
seed s come from `PRNGKey(EVAL_SEED_OFFSET + s)`, a key that training (which draws from seeds s,
s + 1 and s + 2) never uses; the scripted policies use seed 0's. Every policy that acts through
the residual env (Base, Oracle, ResRL, IL, OR, BOR) runs in one compiled evaluation per robot and
floor, at every β (`evaluate.program`); MBC runs in its own wrapper (`train.envs.mbc`), also one
program per robot and floor.

A kill at any moment is safe: `train.run` resumes from its newest intact checkpoint, and an
evaluation or a table is written to a temporary file first and renamed. Rerunning the same
command continues where the last one stopped; `--dry-run` prints what it would do.
JAX's persistent compilation cache is `DIR/jax_cache` unless `--compile-cache` says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import hashlib
import json
import math
import os
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from train import config as config_lib
from train import evaluate as evaluate_lib
from train import evaluator as evaluator_lib
from train import export as export_lib
from train import run as run_lib
from train.envs import biped

ROBOTS = ("kangaroo", "h1_2", "bruce")
LEARNED = ("bor", "or", "resrl", "il")
SCRIPTED = ("oracle", "base", "mbc")
TABLE3_ROWS = ("oracle", "base", "resrl", "il", "mbc", "or", "bor")  # the paper's row order
LABELS = {"oracle": "Oracle (O)", "base": "BasePolicy (B)", "resrl": "ResRL (BR)", "il": "IL",
          "mbc": "MBC", "or": "Ours (OR)", "bor": "Ours (BOR)"}
DEFAULT_SEEDS = {"bor": (0, 1, 2), "il": (0, 1, 2), "or": (0,), "resrl": (0,)}
# The paper trains for 10k episodes of 10 s at 200 Hz.
DEFAULT_TIMESTEPS = 20_000_000
EVAL_SEED_OFFSET = 10_000
TABLE4_BETAS = (0.1, 0.3, 0.5, 0.7)
TABLE4_METHODS = ("mbc", "bor")
TERRAIN_ROUGHNESS = (0.005, 0.01, 0.02)
TERRAIN_METHODS = ("oracle", "il", "bor")
STAGES = ("train", "eval", "tables", "figures")
# Keys that this command sets itself: Tables III and IV are defined at β = 1 and per seed.
RESERVED_KEYS = ("robot", "method", "seed", "num_timesteps", "env.beta")
# Added to every run unless --set gives the key: no evaluations during training. The training
# curves come from the training episodes (`train.figures`); `--set num_evals=11` adds evaluations
# with the paper's protocol at 0%, 10%, ..., 100% of training (`trainer.eval_steps`) and draws the
# curves from them. Each evaluation (128 episodes of 5 s) takes 8.6-10.6 s of the run on one
# H200 at 8192 envs, so 11 of them in each of the 24 runs would add about 40 minutes to the
# reproduction; they do not change what is learned.
DEFAULT_SETS = ("num_evals=0",)

# The paper's Table III (all methods at β = 1): per robot and method, success rate (%), DCM
# tracking (cm, mean, std), foot tracking (cm, mean, std) and return (x 10^3, without R_τ).
PAPER_TABLE3 = {
    "kangaroo": {
        "oracle": (100.0, (3.05, 0.30), (0.00, 0.00), 27.86),
        "base": (0.0, (12.73, 1.23), (0.01, 0.01), 2.40),
        "resrl": (10.0, (14.47, 1.39), (69.51, 0.40), 1.72),
        "il": (100.0, (3.86, 0.88), (0.30, 0.04), 24.9),
        "mbc": (0.0, (23.45, 2.45), (1.42, 0.74), 0.72),
        "or": (96.7, (4.64, 1.85), (0.10, 0.02), 21.94),
        "bor": (100.0, (2.61, 0.39), (0.08, 0.01), 25.74),
    },
    "bruce": {
        "oracle": (100.0, (1.49, 0.07), (0.00, 0.00), 28.16),
        "base": (0.0, (8.33, 1.66), (0.02, 0.01), 2.53),
        "resrl": (0.0, (10.18, 1.45), (3.99, 3.22), 0.89),
        "il": (70.0, (3.44, 1.30), (0.70, 0.63), 23.45),
        "mbc": (0.0, (16.14, 2.06), (3.05, 1.69), 0.45),
        "or": (80.0, (2.27, 0.78), (0.54, 0.08), 26.17),
        "bor": (100.0, (1.57, 0.16), (0.45, 0.04), 28.22),
    },
    "h1_2": {
        "oracle": (100.0, (2.26, 0.39), (0.00, 0.00), 30.09),
        "base": (0.0, (12.42, 1.53), (0.04, 0.03), 2.56),
        "resrl": (0.0, (11.93, 1.43), (7.61, 5.61), 0.20),
        "il": (80.0, (3.65, 1.68), (0.62, 0.67), 25.96),
        "mbc": (0.0, (22.01, 2.19), (2.21, 0.94), 0.63),
        "or": (100.0, (2.32, 0.24), (0.27, 0.04), 26.45),
        "bor": (100.0, (2.39, 0.32), (0.28, 0.08), 26.45),
    },
}

# The paper's Table IV (Kangaroo only): per β and method, success rate (%), DCM tracking (cm) and
# foot tracking (cm), means only. Its β = 1 row is Table III's.
PAPER_TABLE4 = {
    "kangaroo": {
        0.1: {"mbc": (100.0, 3.55, 0.15), "bor": (100.0, 4.74, 0.08)},
        0.3: {"mbc": (90.0, 7.09, 0.54), "bor": (100.0, 3.94, 0.08)},
        0.5: {"mbc": (50.0, 13.35, 1.08), "bor": (100.0, 3.33, 0.07)},
        0.7: {"mbc": (10.0, 20.37, 1.45), "bor": (100.0, 2.98, 0.07)},
        1.0: {"mbc": (0.0, 23.45, 1.42), "bor": (100.0, 2.61, 0.08)},
    },
}


# ---------------------------------------------------------------------------------------------
# Runs, cells and the plan.


@dataclasses.dataclass(frozen=True)
class Run:
  """One training run: a method on a robot with one seed, at β = 1."""
  robot: str
  method: str
  seed: int

  @property
  def name(self) -> str:
    return f"{self.robot}_{self.method}_s{self.seed}"


@dataclasses.dataclass(frozen=True)
class Cell:
  """One evaluation: a policy on a robot at one β and floor (roughness 0: the flat plane)."""
  robot: str
  method: str
  seed: int
  beta: float
  roughness: float = 0.0

  @property
  def name(self) -> str:
    name = f"{self.robot}_{self.method}_s{self.seed}_beta{float(self.beta)}"
    return name + (f"_rough{float(self.roughness)}" if self.roughness else "")

  @property
  def eval_seed(self) -> int:
    return EVAL_SEED_OFFSET + self.seed

  @property
  def run(self) -> Optional[Run]:
    return Run(self.robot, self.method, self.seed) if self.method in LEARNED else None


def run_dir(out: str, run: Run) -> str:
  return os.path.join(out, "runs", run.name)


def cell_path(out: str, cell: Cell) -> str:
  return os.path.join(out, "evals", cell.name + ".json")


def read_json(path: str) -> Optional[Any]:
  """The JSON in `path`, or None when it is missing or does not parse (a torn write)."""
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, ValueError):
    return None


def write_json(path: str, value: Any) -> None:
  """Writes `value` to `path` through a temporary file, so that a kill leaves the old or the new
  file, never a part of one."""
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(value, f, indent=1)
  os.replace(tmp, path)


def write_text(path: str, text: str) -> None:
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "w") as f:
    f.write(text)
  os.replace(tmp, path)


def sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for block in iter(lambda: f.read(1 << 20), b""):
      h.update(block)
  return h.hexdigest()


def read_export(directory: str) -> Optional[Dict[str, Any]]:
  """What identifies a run's finished export: {"env_steps", "sha256"} of `directory/export/`,
  or None while it has none that reads (`train.run` writes it last, parameters first)."""
  d = os.path.join(directory, "export")
  config = read_json(os.path.join(d, "config.json"))
  try:
    return {"env_steps": int(config["env_steps"]),
            "sha256": sha256(os.path.join(d, "params.msgpack"))}
  except (OSError, TypeError, KeyError, ValueError):
    return None


def checkpoint_steps(directory: str) -> List[int]:
  """The saved steps under `directory/checkpoints/` (orbax's step folders), oldest first."""
  try:
    names = os.listdir(os.path.join(directory, "checkpoints"))
  except OSError:
    return []
  return sorted(int(n) for n in names if n.isdigit())


def run_action(directory: str, target: int) -> Tuple[str, str]:
  """What the train stage does with the run in `directory`: ("skip" | "resume" | "train", why).

  "skip": its export holds at least `target` steps. "resume": it holds a saved config (and maybe
  checkpoints), so `train.run --resume` continues it (or restarts it from its saved config when
  no checkpoint was written yet). "train": nothing to continue from; a fresh run replaces
  whatever the folder holds.
  """
  export = read_export(directory)
  if export is not None and export["env_steps"] >= target:
    return "skip", f"exported at {export['env_steps']:,} steps"
  steps = checkpoint_steps(directory)
  has_config = read_json(os.path.join(directory, "config.json")) is not None
  if steps:
    return "resume", f"from the checkpoint at {steps[-1]:,} steps"
  if has_config:
    return "resume", "no checkpoint yet: restarts from its saved config"
  return "train", "new run"


def parse_seeds(tokens: Sequence[str], methods: Sequence[str]) -> Dict[str, Tuple[int, ...]]:
  """`--seeds` as {method: seeds}: "N" gives every method seeds 0..N-1, "bor=0,1,2" one method
  its own; later tokens override earlier ones, unnamed methods keep `DEFAULT_SEEDS`.

  Raises:
    ValueError: a malformed token, an unknown method or a seed outside [0, EVAL_SEED_OFFSET - 2).
  """
  seeds = {m: DEFAULT_SEEDS[m] for m in methods}
  for token in tokens:
    for item in token.split():
      name, sep, values = item.partition("=")
      try:
        if not sep:
          n = int(name)
          if n < 1:
            raise ValueError
          seeds = {m: tuple(range(n)) for m in methods}
          continue
        chosen = tuple(int(v) for v in values.split(",") if v.strip())
      except ValueError:
        raise ValueError(f"--seeds expects N (a count >= 1) or METHOD=S[,S...], got {item!r}")
      if name not in LEARNED:
        raise ValueError(f"--seeds: unknown method {name!r}; expected one of {LEARNED}")
      if not chosen:
        raise ValueError(f"--seeds {item}: no seed given")
      if name in seeds:
        seeds[name] = tuple(dict.fromkeys(chosen))
  for m, values in seeds.items():
    bad = [s for s in values if not 0 <= s < EVAL_SEED_OFFSET - 2]
    if bad:
      raise ValueError(f"--seeds: {m} seed {bad[0]} lies outside [0, {EVAL_SEED_OFFSET - 2}), "
                       f"which keeps the evaluation seeds ({EVAL_SEED_OFFSET} + seed) apart "
                       "from training's")
  return seeds


@dataclasses.dataclass
class Options:
  """The parsed command line."""
  out: str
  robots: Tuple[str, ...]
  methods: Tuple[str, ...]
  seeds: Dict[str, Tuple[int, ...]]
  num_timesteps: int
  episodes: int
  seconds: float
  betas: Tuple[float, ...]
  roughness: Tuple[float, ...]
  sets: Tuple[str, ...]
  compile_cache: str
  stages: Tuple[str, ...]
  dry_run: bool

  def runs(self) -> List[Run]:
    """Every training run, seed by seed: all robots and methods at their first seed first."""
    depth = max((len(self.seeds[m]) for m in self.methods), default=0)
    return [Run(r, m, self.seeds[m][i]) for i in range(depth) for r in self.robots
            for m in self.methods if i < len(self.seeds[m])]

  def seeds_of(self, method: str) -> Tuple[int, ...]:
    if method in SCRIPTED:
      return (0,)
    return self.seeds.get(method, ())

  def table3_cells(self) -> List[Cell]:
    rows = [m for m in TABLE3_ROWS if m in SCRIPTED or m in self.methods]
    return [Cell(r, m, s, 1.0) for r in self.robots for m in rows for s in self.seeds_of(m)]

  def table4_cells(self) -> List[Cell]:
    rows = [m for m in TABLE4_METHODS if m in SCRIPTED or m in self.methods]
    return [Cell(r, m, s, b) for r in self.robots for b in self.betas for m in rows
            for s in self.seeds_of(m)]

  def terrain_robot(self) -> str:
    return "kangaroo" if "kangaroo" in self.robots else self.robots[0]

  def terrain_cells(self) -> List[Cell]:
    rows = [m for m in TERRAIN_METHODS if m in SCRIPTED or m in self.methods]
    return [Cell(self.terrain_robot(), m, s, 1.0, r) for r in self.roughness for m in rows
            for s in self.seeds_of(m)]

  def cells(self) -> List[Cell]:
    """Every evaluation, once each (Table IV's β = 1 row is Table III's cells)."""
    out = []
    if "eval" in self.stages or "tables" in self.stages:
      out += self.table3_cells() + self.table4_cells()
    if "figures" in self.stages or "eval" in self.stages:
      out += self.terrain_cells()
    return list(dict.fromkeys(out))


def _floats(text: str, what: str, low: float, high: float) -> Tuple[float, ...]:
  try:
    values = tuple(float(v) for v in text.split(",") if v.strip())
  except ValueError:
    raise SystemExit(f"error: {what} expects comma-separated numbers, got {text!r}") from None
  for v in values:
    if not (math.isfinite(v) and low <= v < high):
      raise SystemExit(f"error: {what}: {v} lies outside [{low}, {high})")
  return values


def parse_args(argv: Optional[List[str]] = None) -> Options:
  """The command line as `Options`, checked before anything compiles.

  Raises:
    SystemExit: a bad flag (one line).
  """
  p = argparse.ArgumentParser(prog="python -m train.reproduce",
                              description=__doc__.split("\n")[0])
  p.add_argument("--out", required=True, help="folder of the runs, evaluations, tables, figures")
  p.add_argument("--robots", default=",".join(ROBOTS))
  p.add_argument("--methods", default="resrl,il,or,bor", help="learned methods to train")
  p.add_argument("--seeds", nargs="+", default=[], metavar="N|METHOD=S,...",
                 help="training seeds: N for every method, or per method (default: bor=0,1,2 "
                      "il=0,1,2 or=0 resrl=0)")
  p.add_argument("--num-timesteps", type=int, default=DEFAULT_TIMESTEPS,
                 help=f"control steps per run (default {DEFAULT_TIMESTEPS:,}: the paper's 10k "
                      "episodes of 10 s)")
  p.add_argument("--episodes", type=int, default=100, help="evaluation episodes per cell")
  p.add_argument("--seconds", type=float, default=5.0, help="evaluation episode length (s)")
  p.add_argument("--betas", default=",".join(map(str, TABLE4_BETAS)),
                 help="Table IV's randomization levels besides 1.0")
  p.add_argument("--roughness", default=",".join(map(str, TERRAIN_ROUGHNESS)),
                 help="heightfield roughness levels (m, elevation std) besides the flat floor")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="train.run --set for every run (repeatable; default "
                      + " ".join(DEFAULT_SETS) + ")")
  p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                 help="JAX's persistent compilation cache (default DIR/jax_cache)")
  p.add_argument("--stages", default=",".join(STAGES), help="which of " + ",".join(STAGES))
  p.add_argument("--dry-run", action="store_true",
                 help="print the runs to train, resume or skip and the evaluations to do, and "
                      "do nothing")
  a = p.parse_args(argv)
  robots = tuple(dict.fromkeys(r.strip() for r in a.robots.split(",") if r.strip()))
  methods = tuple(dict.fromkeys(m.strip() for m in a.methods.split(",") if m.strip()))
  stages = tuple(dict.fromkeys(s.strip() for s in a.stages.split(",") if s.strip()))
  for what, values, known in (("--robots", robots, ROBOTS), ("--methods", methods, LEARNED),
                              ("--stages", stages, STAGES)):
    bad = [v for v in values if v not in known]
    if bad or (not values and what == "--robots"):
      raise SystemExit(f"error: {what}: {bad[0] if bad else 'none given'!r} is not one of "
                       f"{','.join(known)}")
  if a.num_timesteps < 1:
    raise SystemExit(f"error: --num-timesteps must be at least 1, got {a.num_timesteps}")
  if a.episodes < 1:
    raise SystemExit(f"error: --episodes must be at least 1, got {a.episodes}")
  if not (math.isfinite(a.seconds) and a.seconds >= biped.CTRL_DT):
    raise SystemExit(f"error: --seconds must be a finite number >= {biped.CTRL_DT:g} (one "
                     f"control period), got {a.seconds}")
  max_beta = biped.EnvConfig().randomization.max_beta[0]
  betas = tuple(b for b in _floats(a.betas, "--betas", 0.0, max_beta) if b != 1.0)
  roughness = tuple(r for r in _floats(a.roughness, "--roughness", 0.0, math.inf) if r > 0)
  for item in a.set:
    key, sep, _ = item.partition("=")
    if not sep:
      raise SystemExit(f"error: --set expects KEY=VALUE, got {item!r}")
    if key.strip() in RESERVED_KEYS:
      raise SystemExit(f"error: --set {key.strip()}: this command sets it (robot, method and seed "
                       "per run, --num-timesteps, and β = 1 for training)")
  try:
    seeds = parse_seeds(a.seeds, methods)
  except ValueError as e:
    raise SystemExit(f"error: {e}") from None
  given = set(set_overrides(a.set))
  sets = tuple(d for d in DEFAULT_SETS if d.partition("=")[0] not in given) + tuple(a.set)
  cache = a.compile_cache if a.compile_cache is not None else os.path.join(a.out, "jax_cache")
  return Options(out=a.out, robots=robots, methods=methods, seeds=seeds,
                 num_timesteps=a.num_timesteps, episodes=a.episodes, seconds=float(a.seconds),
                 betas=betas, roughness=roughness, sets=sets, compile_cache=cache,
                 stages=stages, dry_run=a.dry_run)


def set_overrides(sets: Sequence[str]) -> Dict[str, str]:
  return {k.strip(): v for k, _, v in (s.partition("=") for s in sets)}


def resolved_configs(opts: Options) -> Dict[Tuple[str, str], Any]:
  """The `PPOConfig` of every (robot, method) as a fresh `train.run` would resolve it: its
  defaults, then `--set`. Checks the overrides before anything trains.

  Raises:
    SystemExit: an unknown key or a bad value (one line).
  """
  overrides = {**set_overrides(opts.sets), "env.beta": 1.0}
  out = {}
  for robot in opts.robots:
    for method in opts.methods or ("bor",):
      try:
        out[(robot, method)] = run_lib.default_config(robot, method, overrides)
      except config_lib.ConfigError as e:
        raise SystemExit(f"error: {robot} {method}: {e}") from None
  return out


def train_argv(opts: Options, run: Run, action: str) -> List[str]:
  """The `train.run` command line of one run (`action` from `run_action`)."""
  argv = ["--robot", run.robot, "--method", run.method, "--seed", str(run.seed),
          "--beta", "1.0", "--num-timesteps", str(opts.num_timesteps),
          "--out", run_dir(opts.out, run), "--compile-cache", opts.compile_cache]
  for item in opts.sets:
    argv += ["--set", item]
  return argv + (["--resume"] if action == "resume" else ["--overwrite"])


# ---------------------------------------------------------------------------------------------
# Evaluation.

class Evaluations:
  """The evaluations of one reproduction: cached on disk per cell, compiled once per env.

  Args:
    opts: the command line.
    configs: `resolved_configs(opts)`, whose env gives the scripted policies the controller
      settings (contact model, QP iterations, WBC overrides) that the runs train with.
  """

  def __init__(self, opts: Options, configs: Dict[Tuple[str, str], Any]):
    self.opts = opts
    self.configs = configs
    self._settings: Dict[str, Dict[str, Any]] = {}

  def settings(self, robot: str) -> Dict[str, Any]:
    """The controller settings of the scripted policies: those an export of this robot's runs
    records (`export.policy_settings` of the training env)."""
    if robot not in self._settings:
      cfg = next(c for (r, _), c in self.configs.items() if r == robot)
      env = biped.BipedEnv(robot, cfg.env)
      self._settings[robot] = export_lib.policy_settings(env)
    return self._settings[robot]

  def identity(self, cell: Cell) -> Optional[Dict[str, Any]]:
    """What a cell's result depends on (None: its run has no finished export yet)."""
    ident = {"robot": cell.robot, "method": cell.method, "seed": cell.seed,
             "beta": float(cell.beta), "roughness": float(cell.roughness),
             "eval_seed": cell.eval_seed, "episodes": self.opts.episodes,
             "seconds": self.opts.seconds}
    if cell.run is None:
      ident["env"] = self.settings(cell.robot)
      ident["export"] = None
      return ident
    directory = run_dir(self.opts.out, cell.run)
    export = read_export(directory)
    if export is None or export["env_steps"] < self.opts.num_timesteps:
      return None
    config = read_json(os.path.join(directory, "export", "config.json")) or {}
    ident["env"] = config.get("env")
    ident["export"] = export
    return ident

  def status(self, cell: Cell) -> str:
    """"cached", "evaluate", or "waits" (for its run's export)."""
    ident = self.identity(cell)
    if ident is None:
      return "waits"
    cached = read_json(cell_path(self.opts.out, cell))
    return "cached" if cached is not None and cached.get("identity") == ident else "evaluate"

  def result(self, cell: Cell) -> Optional[Dict[str, Any]]:
    """The cached result of a cell that is up to date, else None."""
    ident = self.identity(cell)
    cached = read_json(cell_path(self.opts.out, cell))
    if ident is None or cached is None or cached.get("identity") != ident:
      return None
    return cached

  def _env_config(self, cell: Cell, settings: Optional[Dict[str, Any]]):
    fields = export_lib.export_settings({"env": settings})
    return biped.EnvConfig(**fields, beta=float(cell.beta), episode_seconds=self.opts.seconds,
                           terrain_roughness=float(cell.roughness))

  def evaluate(self, cell: Cell) -> Dict[str, Any]:
    """Evaluates one cell and caches it (`cell_path`).

    Raises:
      ValueError: the cell's run has no finished export.
    """
    ident = self.identity(cell)
    if ident is None:
      raise ValueError(f"{cell.name}: {cell.run.name} has no export of "
                       f"{self.opts.num_timesteps:,} steps yet")
    config = self._env_config(cell, ident["env"])
    t0 = time.perf_counter()
    if cell.method == "mbc":
      out = evaluate_lib.evaluate(cell.robot, "mbc", cell.beta, self.opts.episodes,
                                  cell.eval_seed, self.opts.seconds, env_config=config)
      metrics = {k: out[k] for k in ("success_rate", "dcm_tracking_cm", "foot_tracking_cm",
                                     "return", "survived_s")}
    else:
      if cell.run is None:  # Base or Oracle, with any actor of the runs' network
        cfg = next(c for (r, _), c in self.configs.items() if r == cell.robot)
        env, networks, run = evaluate_lib.program(cell.robot, config, cfg.network,
                                                  self.opts.episodes)
        actor_params = evaluate_lib.placeholder_actor(env, networks)
        weights = evaluator_lib.MIX_WEIGHTS[cell.method]
      else:
        directory = os.path.join(run_dir(self.opts.out, cell.run), "export")
        exported_networks, actor_params, export_config = evaluate_lib.exported_actor(directory)
        env, networks, run = evaluate_lib.program(cell.robot, config, exported_networks.config,
                                                  self.opts.episodes)
        if (exported_networks.observation_size["state"] != env.observation_size["state"]
            or exported_networks.action_size != env.action_size):
          raise ValueError(f"{cell.name}: the export does not fit {cell.robot}'s env")
        weights = evaluator_lib.MIX_WEIGHTS[
            "residual" if export_config.get("residual", True) else "direct"]
      episodes = run((jnp.asarray(weights, jnp.float32), actor_params),
                     jax.random.PRNGKey(cell.eval_seed), jnp.float32(cell.beta))
      metrics = evaluator_lib.paper_metrics(jax.device_get(episodes), env.dt)
    wall = time.perf_counter() - t0
    result = {"identity": ident, **metrics, "wall_time_s": round(wall, 2),
              "device": jax.devices()[0].device_kind,
              "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_json(cell_path(self.opts.out, cell), result)
    return result


# ---------------------------------------------------------------------------------------------
# Tables.


def _mean_std(values: Sequence[float]) -> List[float]:
  v = np.asarray(values, float)
  return [float(v.mean()), float(v.std())]


def aggregate(results: Sequence[Dict[str, Any]]) -> Optional[Dict[str, Any]]:
  """One table cell from the evaluations of its seeds.

  One seed: success (%), DCM and foot tracking (cm, mean ± std over episodes) and the return
  (x 10^3, mean over episodes) as the evaluation gives them. Several: each metric's per-seed
  value as mean ± std across seeds.
  """
  results = [r for r in results if r is not None]
  if not results:
    return None
  seeds = [r["identity"]["seed"] for r in results]
  steps = [r["identity"]["export"]["env_steps"] for r in results if r["identity"]["export"]]
  out = {"seeds": seeds, "env_steps": steps, "episodes": results[0]["identity"]["episodes"],
         "spread": "episodes" if len(results) == 1 else "seeds"}
  if len(results) == 1:
    r = results[0]
    out.update(success=[r["success_rate"], None], dcm_cm=list(r["dcm_tracking_cm"]),
               foot_cm=list(r["foot_tracking_cm"]), return_k=[r["return"] / 1e3, None])
  else:
    out.update(success=_mean_std([r["success_rate"] for r in results]),
               dcm_cm=_mean_std([r["dcm_tracking_cm"][0] for r in results]),
               foot_cm=_mean_std([r["foot_tracking_cm"][0] for r in results]),
               return_k=_mean_std([r["return"] / 1e3 for r in results]))
  return out


def _fmt(pair, digits: int = 2) -> str:
  if pair is None:
    return "not yet measured"
  mean, std = pair
  return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _steps(n: float) -> str:
  return f"{n / 1e6:.2f} M" if n >= 1e5 else f"{n:,.0f}"


def _paper_pair(value) -> str:
  if isinstance(value, tuple):
    return f"{value[0]:.2f} ± {value[1]:.2f}"
  return f"{value:g}"


def protocol(opts: Options) -> Dict[str, Any]:
  return {"beta_training": 1.0, "episodes": opts.episodes, "episode_seconds": opts.seconds,
          "command_period_s": 2.0, "eval_seed": f"{EVAL_SEED_OFFSET} + training seed",
          "num_timesteps": opts.num_timesteps, "set": list(opts.sets)}


def table3(opts: Options, ev: Evaluations) -> Tuple[str, Dict[str, Any]]:
  """Table III (markdown, JSON): every method on every robot at β = 1, ours beside the paper's."""
  rows = [m for m in TABLE3_ROWS if m in SCRIPTED or m in opts.methods]
  data = {"protocol": protocol(opts), "robots": {}}
  lines = ["# Table III: comparison of the methods at β = 1", "",
           _protocol_line(opts), "",
           "Ours: one seed gives mean ± std over episodes; several give mean ± std across seeds "
           "of each seed's value. Return: the rewards of the paper's reward table "
           f"(`train.envs.rewards`) but R_τ, summed over the {opts.seconds:g} s episode, x 10³. "
           "Paper: its Table III (10 episodes of 5 s per cell).", ""]
  for robot in opts.robots:
    data["robots"][robot] = {}
    lines += [f"## {robot}", "",
              "| method | seeds | env steps | success % | paper | DCM cm | paper | foot cm | paper "
              "| return x10³ | paper |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in rows:
      cells = [Cell(robot, m, s, 1.0) for s in opts.seeds_of(m)]
      ours = aggregate([ev.result(c) for c in cells])
      paper = PAPER_TABLE3.get(robot, {}).get(m)
      data["robots"][robot][m] = {
          "ours": ours, "seeds_planned": list(opts.seeds_of(m)),
          "paper": None if paper is None else {"success": paper[0], "dcm_cm": list(paper[1]),
                                               "foot_cm": list(paper[2]), "return_k": paper[3]}}
      seeds = "-" if m in SCRIPTED else (f"{len(ours['seeds'])}/{len(cells)}" if ours
                                         else f"0/{len(cells)}")
      steps = _steps(np.mean(ours["env_steps"])) if ours and ours["env_steps"] else "-"
      g = (lambda k: ours[k]) if ours else (lambda k: None)
      p = paper or ("-",) * 4
      lines.append(f"| {LABELS[m]} | {seeds} | {steps} | {_fmt(g('success'), 1)} | "
                   f"{_paper_pair(p[0]) if paper else '-'} | {_fmt(g('dcm_cm'))} | "
                   f"{_paper_pair(p[1]) if paper else '-'} | {_fmt(g('foot_cm'))} | "
                   f"{_paper_pair(p[2]) if paper else '-'} | {_fmt(g('return_k'))} | "
                   f"{_paper_pair(p[3]) if paper else '-'} |")
    lines.append("")
  return "\n".join(lines), data


def table4(opts: Options, ev: Evaluations) -> Tuple[str, Dict[str, Any]]:
  """Table IV (markdown, JSON): MBC and BOR against β on every robot, the paper's Kangaroo values
  beside."""
  methods = [m for m in TABLE4_METHODS if m in SCRIPTED or m in opts.methods]
  betas = tuple(sorted(set(opts.betas) | {1.0}))
  data = {"protocol": protocol(opts), "robots": {}}
  lines = ["# Table IV: randomization level β at evaluation, MBC against BOR", "",
           _protocol_line(opts), "",
           "Every policy is trained at β = 1 and evaluated at each β. Each cell: ours (the "
           "paper's, Kangaroo only; its β = 1 row is Table III's). Ours: mean over episodes "
           "(one seed) or mean ± std across seeds.", ""]
  for robot in opts.robots:
    paper = PAPER_TABLE4.get(robot, {})
    data["robots"][robot] = {}
    head = " | ".join(f"{LABELS[m]} {k}" for k in ("success %", "DCM cm", "foot cm")
                      for m in methods)
    lines += [f"## {robot}", "", f"| β | {head} |", "|---|" + "---|" * (3 * len(methods))]
    for beta in betas:
      row = {}
      for m in methods:
        ours = aggregate([ev.result(Cell(robot, m, s, beta)) for s in opts.seeds_of(m)])
        ref = paper.get(beta, {}).get(m)
        row[m] = {"ours": ours, "paper": None if ref is None else
                  {"success": ref[0], "dcm_cm": ref[1], "foot_cm": ref[2]}}
      data["robots"][robot][str(beta)] = row
      cells = []
      for key, index, digits in (("success", 0, 1), ("dcm_cm", 1, 2), ("foot_cm", 2, 2)):
        for m in methods:
          ours = row[m]["ours"]
          value = ours[key] if ours else None
          if value is not None and ours["spread"] == "episodes":
            value = [value[0], None]
          text = _fmt(value, digits)
          if row[m]["paper"] is not None:
            text += f" ({row[m]['paper'][key]:g})"
          cells.append(text)
      lines.append(f"| {beta:g} | " + " | ".join(cells) + " |")
    lines.append("")
  return "\n".join(lines), data


def _protocol_line(opts: Options) -> str:
  return (f"Protocol: {opts.episodes} episodes of {opts.seconds:g} s per cell under Table I's "
          f"randomization, the command drawn anew every 2 s, early termination on a fall; "
          f"evaluation seed {EVAL_SEED_OFFSET} + the training seed; runs trained for "
          f"{opts.num_timesteps:,} steps at β = 1"
          + (f" with --set {' '.join(opts.sets)}" if opts.sets else "") + ".")


# ---------------------------------------------------------------------------------------------
# The command.


def print_plan(opts: Options, ev: Evaluations) -> Dict[str, Any]:
  """Prints (and returns) what the stages would do now."""
  runs = [(r, *run_action(run_dir(opts.out, r), opts.num_timesteps)) for r in opts.runs()]
  print(f"plan for {opts.out}: {len(runs)} runs of {opts.num_timesteps:,} steps, stages "
        f"{','.join(opts.stages)}, compile cache {opts.compile_cache}", flush=True)
  width = max([len(r.name) for r, _, _ in runs] + [10])
  if "train" in opts.stages:
    for r, action, why in runs:
      print(f"  train  {r.name:<{width}}  {action:<6}  {why}")
  pending = {r.name for r, action, _ in runs if action != "skip"}
  cells = []
  for c in opts.cells():
    state = ev.status(c)
    if state == "waits" and "train" in opts.stages and c.run and c.run.name in pending:
      state = "after training"
    cells.append((c, state))
  if "eval" in opts.stages:
    cw = max([len(c.name) for c, _ in cells] + [10])
    for c, state in cells:
      extra = (f" ({c.run.name} has no export of {opts.num_timesteps:,} steps)"
               if state == "waits" else "")
      print(f"  eval   {c.name:<{cw}}  {state}{extra}")
  counts = {s: sum(1 for _, x in cells if x == s) for s in ("cached", "evaluate", "after training",
                                                            "waits")}
  print(f"  {sum(1 for _, a, _ in runs if a == 'train')} to train, "
        f"{sum(1 for _, a, _ in runs if a == 'resume')} to resume, "
        f"{sum(1 for _, a, _ in runs if a == 'skip')} finished; evaluations: "
        + ", ".join(f"{n} {s}" for s, n in counts.items()), flush=True)
  if "figures" in opts.stages:
    from train import figures  # pylint: disable=g-import-not-at-top  (it imports this module)
    for name, what in figures.plan(opts):
      print(f"  figure {name}: {what}")
  return {"runs": [(r.name, a) for r, a, _ in runs], "cells": [(c.name, s) for c, s in cells]}


def train_stage(opts: Options) -> List[str]:
  """Trains, resumes or skips every run; returns the names of the runs that failed."""
  failed = []
  for run in opts.runs():
    action, why = run_action(run_dir(opts.out, run), opts.num_timesteps)
    if action == "skip":
      print(f"[train] {run.name}: skipped ({why})", flush=True)
      continue
    print(f"[train] {run.name}: {action} ({why})", flush=True)
    t0 = time.perf_counter()
    try:
      run_lib.main(train_argv(opts, run, action))
    except SystemExit as e:
      if e.code not in (None, 0):
        print(f"[train] {run.name} failed: {e.code}", file=sys.stderr, flush=True)
        failed.append(run.name)
        continue
    print(f"[train] {run.name}: done in {time.perf_counter() - t0:.0f} s", flush=True)
    jax.clear_caches()  # the next run compiles its own programs (or loads them from the cache)
    gc.collect()
  return failed


def eval_stage(opts: Options, ev: Evaluations) -> List[str]:
  """Evaluates every cell that is due; returns those that failed."""
  failed = []
  for cell in opts.cells():
    state = ev.status(cell)
    if state != "evaluate":
      if state == "waits":
        print(f"[eval] {cell.name}: waits for {cell.run.name}", flush=True)
      continue
    t0 = time.perf_counter()
    try:
      r = ev.evaluate(cell)
    except (ValueError, OSError, KeyError) as e:
      print(f"[eval] {cell.name} failed: {e}", file=sys.stderr, flush=True)
      failed.append(cell.name)
      continue
    print(f"[eval] {cell.name}: success {r['success_rate']:.1f}%, DCM "
          f"{r['dcm_tracking_cm'][0]:.2f} cm, foot {r['foot_tracking_cm'][0]:.2f} cm, return "
          f"{r['return'] / 1e3:.2f}e3 ({time.perf_counter() - t0:.0f} s)", flush=True)
  return failed


def tables_stage(opts: Options, ev: Evaluations) -> None:
  for name, build in (("table3", table3), ("table4", table4)):
    text, data = build(opts, ev)
    write_text(os.path.join(opts.out, name + ".md"), text)
    write_json(os.path.join(opts.out, name + ".json"), data)
    print(f"[tables] wrote {os.path.join(opts.out, name)}.md and .json", flush=True)


def main(argv: Optional[List[str]] = None) -> int:
  opts = parse_args(argv)
  configs = resolved_configs(opts)
  ev = Evaluations(opts, configs)
  if opts.dry_run:
    print_plan(opts, ev)
    return 0
  run_lib.enable_compile_cache(run_lib.compile_cache_dir(opts.compile_cache))
  print_plan(opts, ev)
  t0 = time.perf_counter()
  failed = []
  if "train" in opts.stages:
    failed += train_stage(opts)
  if "eval" in opts.stages:
    failed += eval_stage(opts, ev)
  if "tables" in opts.stages:
    tables_stage(opts, ev)
  if "figures" in opts.stages:
    from train import figures  # pylint: disable=g-import-not-at-top  (it imports this module)
    failed += figures.draw_all(opts, ev)
  print(f"finished in {time.perf_counter() - t0:.0f} s"
        + (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
