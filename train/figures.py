"""The paper's figures from a `train.reproduce` folder (matplotlib, Agg, PNG in DIR/figures/).

* `training_curves.png` (the paper's "Quantitative evaluation on the Kangaroo robot"): success
  and return of BOR, OR, ResRL and IL against training episodes of 10 s, one column per robot,
  mean ± std across seeds. From each run's metrics.jsonl: its evaluations (`--set num_evals=N`:
  5 s episodes of the mean action, return without R_τ) where it has any, else its training
  episodes (10 s, sampled actions, return with R_τ), dashed.
* `torque_tracking.png` ("Torque tracking on the right hip pitch joint"): the right hip pitch
  torque over 2 s of one BOR episode: the base policy's τ_b, the applied τ = clip(τ_b + τ_r) and
  the oracle's τ*.
* `dcm_foot_tracking.png` ("Quantitative evaluation on DCM and foot tracking"): top views of BOR
  walking H1-2 straight at 0.2 m/s and Kangaroo at 0.2 m/s and 0.2 rad/s: the planned DCM
  ξ_des, the measured DCM, the planned footholds (green left, orange right) and the measured
  feet, with both errors over time below.
* `uneven_terrain.png` ("Evaluation on uneven terrain"): success and DCM tracking of Oracle, IL
  and BOR on heightfields of rising roughness (`EnvConfig.terrain_roughness`; 0 is the flat
  floor of Table III).

The torque and the DCM figures replay the policy in C MuJoCo (`train.replay.Replay`: the env's
own control tick, with the oracle's QP solved beside the learned action) under a constant command
from t = 5 ms (the first tick plans a standing start), β = 1, on the episode drawn from
`PRNGKey(EVAL_SEED_OFFSET + seed)`. Their traces are cached in DIR/figures/data/.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  pylint: disable=wrong-import-position

from train import replay  # noqa: E402  pylint: disable=wrong-import-position
from train import reproduce  # noqa: E402  pylint: disable=wrong-import-position
from wbc_jax import dynamics  # noqa: E402  pylint: disable=wrong-import-position

CURVE_METHODS = ("bor", "or", "resrl", "il")
COLORS = {"bor": "tab:blue", "or": "tab:purple", "resrl": "tab:red", "il": "tab:green",
          "oracle": "k", "base": "tab:gray", "mbc": "tab:brown"}
# The DCM figure's commands (vx m/s, vy m/s, wz rad/s); the torque figure uses its robot's.
TRACE_COMMANDS = {"h1_2": (0.2, 0.0, 0.0), "kangaroo": (0.2, 0.0, 0.2), "bruce": (0.1, 0.0, 0.0)}
TRACE_SECONDS = 5.0
TORQUE_JOINT = "right_hip_pitch"
TORQUE_WINDOW = (1.0, 3.0)  # s of the episode: 2 s of walking after the start
# Commands never change after t = 0 in a trace (its own command is set after the first tick).
FIXED_COMMAND_PERIOD = 1e4  # s


def figures_dir(out: str) -> str:
  return os.path.join(out, "figures")


# ---------------------------------------------------------------------------------------------
# Training curves.


def learning_series(directory: str) -> Optional[Dict[str, Any]]:
  """A run's learning curve from its metrics.jsonl and config.json.

  Returns:
    {"source": "eval" | "training", "episodes": (K,) training episodes of `episode_length` steps,
    "success": (K,) %, "return_k": (K,) x 10^3}, or None when the run has no usable row.
    "eval" rows give the return of a 5 s episode without R_τ (eval/return_no_torque, a
    per-step mean, times eval/length); "training" rows that of a 10 s training episode with R_τ.
  """
  config = reproduce.read_json(os.path.join(directory, "config.json")) or {}
  length = float(config.get("episode_length", 2000)) * float(config.get("action_repeat", 1))
  rows = []
  try:
    with open(os.path.join(directory, "metrics.jsonl")) as f:
      for line in f:
        try:
          rows.append(json.loads(line))
        except ValueError:  # a line cut short by a kill
          continue
  except OSError:
    return None
  evals = sorted({int(r["eval/env_steps"]): r for r in rows
                  if r.get("eval/success") is not None}.items())
  if len(evals) >= 2:
    steps = np.array([s for s, _ in evals], float)
    return {"source": "eval", "episodes": steps / length,
            "success": np.array([100 * r["eval/success"] for _, r in evals]),
            "return_k": np.array([r["eval/return_no_torque"] * r["eval/length"] / 1e3
                                  for _, r in evals])}
  train = [r for r in rows if r.get("episode/success") is not None and "update" in r]
  if not train:
    return None
  steps = np.array([r["env_steps"] for r in train], float)
  window = max(1, len(train) // 50)
  return {"source": "training", "episodes": steps / length,
          "success": _trailing_mean([100 * r["episode/success"] for r in train], window),
          "return_k": _trailing_mean([r["episode/return"] / 1e3 for r in train], window)}


def _trailing_mean(values: Sequence[float], n: int) -> np.ndarray:
  """Means over the last `n` values (fewer at the start)."""
  v = np.asarray(values, float)
  c = np.cumsum(np.insert(v, 0, 0.0))
  i = np.arange(1, len(v) + 1)
  start = np.maximum(i - n, 0)
  return (c[i] - c[start]) / (i - start)


def mean_band(series: Sequence[Dict[str, Any]], key: str):
  """(x, mean, std) of several seeds' curves on the first seed's x (interpolated; NaN outside a
  seed's range)."""
  x = max(series, key=lambda s: len(s["episodes"]))["episodes"]
  ys = np.stack([np.interp(x, s["episodes"], s[key], left=np.nan, right=np.nan) for s in series])
  with np.errstate(invalid="ignore"):
    return x, np.nanmean(ys, axis=0), np.nanstd(ys, axis=0)


def training_curves(opts, path: str) -> Dict[str, Any]:
  """The training curves of every robot of `opts`; returns what was drawn."""
  robots = opts.robots
  fig, axes = plt.subplots(2, len(robots), figsize=(4.2 * len(robots), 6.2), squeeze=False)
  drawn = {}
  for j, robot in enumerate(robots):
    for m in [m for m in CURVE_METHODS if m in opts.methods]:
      series = [s for s in (learning_series(reproduce.run_dir(opts.out,
                                                              reproduce.Run(robot, m, seed)))
                            for seed in opts.seeds_of(m)) if s is not None]
      if not series:
        continue
      source = "eval" if any(s["source"] == "eval" for s in series) else "training"
      series = [s for s in series if s["source"] == source]
      drawn[f"{robot}/{m}"] = {"source": source, "seeds": len(series)}
      for i, key in enumerate(("success", "return_k")):
        x, mean, std = mean_band(series, key)
        ax = axes[i, j]
        ax.plot(x, mean, color=COLORS[m], ls="-" if source == "eval" else "--",
                label=f"{reproduce.LABELS[m]} ({len(series)} seed{'s' * (len(series) > 1)})")
        if len(series) > 1:
          ax.fill_between(x, mean - std, mean + std, color=COLORS[m], alpha=0.2, lw=0)
    axes[0, j].set_title(robot)
    axes[0, j].set_ylabel("success rate (%)")
    axes[1, j].set_ylabel("return (x10³)")
    axes[1, j].set_xlabel("training episodes (10 s each)")
    for i in range(2):
      axes[i, j].grid(alpha=0.3)
      if not axes[i, j].get_lines():
        axes[i, j].text(0.5, 0.5, "no training metrics yet", ha="center", va="center",
                        transform=axes[i, j].transAxes, color="0.5")
    if axes[0, j].get_lines():
      axes[0, j].legend(fontsize=7, loc="lower right")
  fig.suptitle("Training progress: solid, evaluations (5 s, mean action, return without R_τ); "
               "dashed, training episodes (10 s, return with R_τ)", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return drawn


# ---------------------------------------------------------------------------------------------
# Traces of one episode in C MuJoCo.


def record_trace(robot: str, directory: str, command: Sequence[float], seconds: float,
                 seed: int) -> Dict[str, Any]:
  """One BOR (or other learned) episode at β = 1 under a constant command, replayed in C MuJoCo.

  Args:
    robot: the robot of the run.
    directory: a `train.run` folder (its export is the policy).
    command: (3,) (vx, vy, wz), in effect from the second tick on.
    seconds: episode length (s).
    seed: the episode is the one of `PRNGKey(EVAL_SEED_OFFSET + seed)`.

  Returns:
    Lists per control step: time (s); tau_base, tau_oracle (the τ_b and τ* that the tick before
    the step computed) and tau_applied (clip(τ_b + τ_r), before the motor efficiency), each
    (nu,) N·m; dcm, dcm_ref (3,) m (measured on the true model, and the planner's); foot_pos
    (2, 3) m; foothold (2, 3) the planner's lift-off and stance footholds, foothold_yaw (2,),
    stance_side; dcm_error, foot_error (2,) m; and the episode's end ("terminated", "reason").

  Raises:
    replay.ReplayError: an unreadable export or one that does not fit the robot.
  """
  learned = replay.load_policy(directory)
  config = replay.policy_env_config(learned, 1.0, seconds, command_fraction=(0.0, 0.0, 0.0),
                                    command_period=FIXED_COMMAND_PERIOD)
  # The replay solves the oracle's QP only for a policy named "oracle"; in residual mode, with
  # the learned action passed to every step, it records τ* beside the learned policy's torque.
  rep = replay.Replay(robot, replay.Policy("oracle", residual=learned.residual), config)
  env = rep.env
  if (int(learned.config["observation_size"]),) != env.observation_size["state"]:
    raise replay.ReplayError(f"the export in {directory} does not fit {robot}'s env")
  ep = rep.reset(jax.random.PRNGKey(reproduce.EVAL_SEED_OFFSET + seed))
  ep.info["command"] = jnp.asarray(command, jnp.float32)
  carry = learned.init_carry()
  b = env.walker.wbc_cfg.b
  keys = ("time", "tau_base", "tau_oracle", "tau_applied", "dcm", "dcm_ref", "foot_pos",
          "foothold", "foothold_yaw", "stance_side", "dcm_error", "foot_error")
  out = {k: [] for k in keys}
  for _ in range(rep.episode_length):
    tau_base = np.asarray(ep.info["base_torque"])
    tau_oracle = np.asarray(ep.info["oracle_torque"])
    carry, action = learned.policy_fn(carry, ep.obs)
    row = rep.step(ep, np.asarray(action))
    dynamics.forward_mujoco(ep.model, ep.data)
    dyn = dynamics.from_mujoco(ep.model, ep.data, env.walker.spec)
    planner = jax.device_get(ep.info["planner"])
    values = {"time": row["time"], "tau_base": tau_base, "tau_oracle": tau_oracle,
              "tau_applied": np.asarray(ep.info["last_torque"]),
              "dcm": np.asarray(dyn.com) + b * np.asarray(dyn.com_vel),
              "dcm_ref": np.asarray(planner.dcm), "foot_pos": np.asarray(dyn.foot_pos),
              "foothold": np.asarray(planner.footstep_pos[:2]),
              "foothold_yaw": np.asarray(planner.footstep_yaw[:2]),
              "stance_side": int(planner.stance_side), "dcm_error": row["dcm_error"],
              "foot_error": row["foot_error"]}
    for k, v in values.items():
      out[k].append(np.asarray(v).tolist())
    if ep.done:
      break
  out.update(terminated=bool(ep.done), reason=ep.reason, robot=robot, command=list(command),
             actuators=[env.mj_model.actuator(i).name for i in range(env.mj_model.nu)],
             foot_polygon=np.asarray(env.robot.foot_polygon).tolist())
  return out


def trace(opts, robot: str, seed: int = 0) -> Optional[Dict[str, Any]]:
  """The cached trace of `robot`'s BOR run of `seed` (recorded when its export changed), or None
  when that run has no finished export."""
  run = reproduce.Run(robot, "bor", seed)
  directory = reproduce.run_dir(opts.out, run)
  export = reproduce.read_export(directory)
  if export is None or export["env_steps"] < opts.num_timesteps:
    return None
  ident = {"export": export, "command": list(TRACE_COMMANDS[robot]), "seconds": TRACE_SECONDS,
           "seed": seed}
  path = os.path.join(figures_dir(opts.out), "data", f"trace_{run.name}.json")
  cached = reproduce.read_json(path)
  if cached is not None and cached.get("identity") == ident:
    return cached
  data = record_trace(robot, directory, TRACE_COMMANDS[robot], TRACE_SECONDS, seed)
  data["identity"] = ident
  reproduce.write_json(path, data)
  return data


def torque_tracking(data: Optional[Dict[str, Any]], path: str, why: str = "") -> None:
  """The torque tracking figure from a trace (`record_trace`); a placeholder naming `why` when
  there is none."""
  fig, ax = plt.subplots(figsize=(7.5, 3.4))
  if data is None:
    ax.text(0.5, 0.5, why, ha="center", va="center", transform=ax.transAxes, color="0.4",
            wrap=True)
    ax.set_axis_off()
  else:
    j = data["actuators"].index(TORQUE_JOINT)
    t = np.asarray(data["time"])
    lo, hi = TORQUE_WINDOW
    if t[-1] < hi:  # a short (or fallen) episode: its last 2 s
      lo, hi = max(0.0, t[-1] - (hi - lo)), t[-1]
    sel = (t >= lo) & (t <= hi)
    for key, label, style in (("tau_base", r"Base $\tau_b$", dict(color="tab:gray", lw=0.8)),
                              ("tau_applied", r"BOR $\tau_b + \tau_r$",
                               dict(color="tab:blue", lw=1.3)),
                              ("tau_oracle", r"Oracle $\tau^*$", dict(color="k", lw=1.0,
                                                                     ls="--"))):
      ax.plot(t[sel], np.asarray(data[key])[sel, j], label=label, **style)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{TORQUE_JOINT} torque (N·m)")
    cmd = data["command"]
    ax.set_title(f"{data['robot']}: torque tracking, command ({cmd[0]:g} m/s, {cmd[1]:g} m/s, "
                 f"{cmd[2]:g} rad/s), β = 1" + (f"; fell ({data['reason']}) at {t[-1]:.2f} s"
                                               if data["terminated"] else ""), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


def _footprint(polygon, pos, yaw) -> np.ndarray:
  """Closed outline (5, 2) of a foot's contact points' bounding box at `pos` (3,), `yaw`."""
  p = np.asarray(polygon, float)
  x0, x1 = p[:, 0].min(), p[:, 0].max()
  y0, y1 = p[:, 1].min(), p[:, 1].max()
  if y1 - y0 < 0.02:  # a line foot: draw it 2 cm wide
    y0, y1 = (y0 + y1) / 2 - 0.01, (y0 + y1) / 2 + 0.01
  box = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
  c, s = math.cos(yaw), math.sin(yaw)
  return box @ np.array([[c, s], [-s, c]]) + np.asarray(pos)[:2]


def dcm_foot_tracking(traces: Dict[str, Optional[Dict[str, Any]]], path: str,
                      why: Dict[str, str]) -> None:
  """The DCM and foot tracking figure: per robot a top view and the errors over time; a
  placeholder where a trace is missing (`why[robot]`)."""
  robots = list(traces)
  fig = plt.figure(figsize=(6.0 * len(robots), 7.5))
  grid = fig.add_gridspec(3, len(robots), height_ratios=(3, 1, 1))
  feet = ("tab:green", "tab:orange")  # left, right
  for j, robot in enumerate(robots):
    data = traces[robot]
    top = fig.add_subplot(grid[0, j])
    if data is None:
      top.text(0.5, 0.5, why.get(robot, ""), ha="center", va="center", transform=top.transAxes,
               color="0.4", wrap=True)
      top.set_axis_off()
      top.set_title(robot)
      continue
    # The footholds stepped on: both feet at the start, then the new stance foot at every
    # touchdown (where the stance side changes), as the planner replans from it.
    sides = data["stance_side"]
    for k, (hold, yaw, side) in enumerate(zip(data["foothold"], data["foothold_yaw"], sides)):
      rows = ((0, 1 - side), (1, side)) if k == 0 else ((1, side),) if side != sides[k - 1] else ()
      for row, foot in rows:
        outline = _footprint(data["foot_polygon"], hold[row], yaw[row])
        top.fill(outline[:, 0], outline[:, 1], color=feet[foot], alpha=0.25, lw=0)
        top.plot(outline[:, 0], outline[:, 1], color=feet[foot], lw=1.0)
    ref, dcm, foot = (np.asarray(data[k]) for k in ("dcm_ref", "dcm", "foot_pos"))
    top.plot(ref[:, 0], ref[:, 1], color="tab:red", lw=1.4, label=r"$\xi_{des}$")
    top.plot(dcm[:, 0], dcm[:, 1], color="tab:blue", lw=1.0, label=r"$\xi$ measured")
    for k in range(2):
      top.plot(foot[:, k, 0], foot[:, k, 1], color=feet[k], lw=0.6, ls=":")
    top.plot([], [], color=feet[0], label="left footholds")
    top.plot([], [], color=feet[1], label="right footholds")
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    cmd = data["command"]
    top.set_title(f"{robot}: BOR at ({cmd[0]:g} m/s, {cmd[1]:g} m/s, {cmd[2]:g} rad/s), β = 1"
                  + (f"; fell at {data['time'][-1]:.2f} s" if data["terminated"] else ""),
                  fontsize=9)
    top.legend(fontsize=7, loc="best")
    top.grid(alpha=0.3)
    t = np.asarray(data["time"])
    ax = fig.add_subplot(grid[1, j])
    ax.plot(t, 100 * np.asarray(data["dcm_error"]), color="tab:blue")
    ax.set_ylabel("DCM error (cm)")
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[2, j])
    fe = 100 * np.asarray(data["foot_error"])
    for k in range(2):
      ax.plot(t, fe[:, k], color=feet[k], lw=0.8)
    ax.set_ylabel("foot error (cm)")
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Uneven terrain.


def terrain_results(opts, ev) -> Dict[str, Dict[float, Optional[Dict[str, Any]]]]:
  """{method: {roughness: `reproduce.aggregate` of its seeds}} of the terrain robot, the flat
  floor (0) from Table III's cells."""
  robot = opts.terrain_robot()
  out = {}
  for m in [m for m in reproduce.TERRAIN_METHODS if m in reproduce.SCRIPTED or m in opts.methods]:
    out[m] = {r: reproduce.aggregate([ev.result(reproduce.Cell(robot, m, s, 1.0, r))
                                      for s in opts.seeds_of(m)])
              for r in (0.0,) + tuple(opts.roughness)}
  return out


def uneven_terrain(robot: str, results, path: str) -> None:
  """The uneven-terrain figure: success and DCM tracking against the heightfield's roughness."""
  fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
  for m, by_level in results.items():
    levels = [r for r, v in sorted(by_level.items()) if v is not None]
    if not levels:
      continue
    x = 100 * np.asarray(levels)
    for ax, key in zip(axes, ("success", "dcm_cm")):
      mean = np.array([by_level[r][key][0] for r in levels])
      std = np.array([by_level[r][key][1] or 0.0 for r in levels])
      ax.errorbar(x, mean, yerr=std, color=COLORS[m], marker="o", ms=4, capsize=3,
                  label=reproduce.LABELS[m])
  axes[0].set_ylabel("success rate (%)")
  axes[0].set_ylim(-5, 105)
  axes[1].set_ylabel("DCM tracking (cm)")
  for ax in axes:
    ax.set_xlabel("terrain roughness (cm, elevation std)")
    ax.grid(alpha=0.3)
    if not ax.get_lines():
      ax.text(0.5, 0.5, "not yet evaluated", ha="center", va="center", transform=ax.transAxes,
              color="0.5")
  if axes[0].get_lines():
    axes[0].legend(fontsize=8)
  fig.suptitle(f"{robot} on uneven terrain, β = 1 (error bars: std over episodes for one seed, "
               "across seeds for several)", fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=120)
  plt.close(fig)


# ---------------------------------------------------------------------------------------------
# All of them.


def _trace_robots(opts) -> Tuple[List[str], str]:
  """(robots of the DCM figure, robot of the torque figure)."""
  fig5 = [r for r in ("h1_2", "kangaroo") if r in opts.robots] or [opts.robots[0]]
  fig4 = next((r for r in ("kangaroo", "h1_2", "bruce") if r in opts.robots), opts.robots[0])
  return fig5, fig4


def plan(opts) -> List[Tuple[str, str]]:
  """What each figure is drawn from, for `--dry-run`."""
  fig5, fig4 = _trace_robots(opts)
  curves = ", ".join(m for m in CURVE_METHODS if m in opts.methods) or "no learned method"
  return [("training_curves.png", f"metrics.jsonl of the {curves} runs"),
          ("torque_tracking.png", f"a C MuJoCo replay of {fig4}_bor_s0"),
          ("dcm_foot_tracking.png", "C MuJoCo replays of " + ", ".join(f"{r}_bor_s0"
                                                                      for r in fig5)),
          ("uneven_terrain.png", f"{opts.terrain_robot()}: Oracle, IL, BOR at roughness 0, "
           + ", ".join(f"{r:g}" for r in opts.roughness) + " m")]


def draw_all(opts, ev) -> List[str]:
  """Draws every figure into DIR/figures/; returns the names of those that failed."""
  os.makedirs(figures_dir(opts.out), exist_ok=True)
  failed = []
  path = lambda name: os.path.join(figures_dir(opts.out), name)
  drawn = training_curves(opts, path("training_curves.png"))
  print(f"[figures] training_curves.png: {len(drawn)} curves", flush=True)
  fig5, fig4 = _trace_robots(opts)
  traces, why = {}, {}
  for robot in dict.fromkeys(fig5 + [fig4]):
    if "bor" not in opts.methods:
      why[robot] = "BOR is not among --methods"
      traces[robot] = None
      continue
    try:
      traces[robot] = trace(opts, robot)
    except (replay.ReplayError, ValueError, OSError) as e:
      print(f"[figures] trace of {robot}_bor_s0 failed: {e}", flush=True)
      failed.append(f"trace {robot}")
      traces[robot] = None
    if traces[robot] is None:
      why.setdefault(robot, f"{robot}_bor_s0 has no export of {opts.num_timesteps:,} steps "
                            "yet")
  torque_tracking(traces[fig4], path("torque_tracking.png"), why.get(fig4, ""))
  dcm_foot_tracking({r: traces[r] for r in fig5}, path("dcm_foot_tracking.png"), why)
  print("[figures] torque_tracking.png, dcm_foot_tracking.png: "
        + ", ".join(f"{r} {'drawn' if traces[r] else 'missing'}" for r in traces), flush=True)
  results = terrain_results(opts, ev)
  uneven_terrain(opts.terrain_robot(), results, path("uneven_terrain.png"))
  reproduce.write_json(path("uneven_terrain.json"),
                       {m: {str(r): v for r, v in by.items()} for m, by in results.items()})
  print("[figures] uneven_terrain.png", flush=True)
  return failed
