"""Planner configuration: one frozen dataclass, validated when it is built (outside `jit`)."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Mapping

import numpy as np

STANDARD_GRAVITY = 9.81  # m/s^2, used when no model is given.


class PlannerConfigError(ValueError):
  """Raised when a planner configuration is not physically meaningful."""


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
  """Parameters of the DCM/VRP walking planner (SI units).

  The config is hashable and holds only Python scalars and tuples, so it can be closed over or
  passed as a static argument to `jax.jit`. Everything that changes at run time (the command, the
  time, the foot poses, the mass under randomization) is a traced array instead.

  Attributes:
    com_height: Delta z of the paper, the CoM height above the soles (m). VRP waypoints sit this
      high above the footsteps, and b = sqrt(Delta z / g) (eq. 2).
    single_support_duration: duration of a single-support phase (s).
    double_support_duration: duration of a double-support phase (s).
    stance_width: lateral distance between the feet's centres (m).
    swing_height: apex of the swing foot above its lift-off/touch-down line, at mid-swing (m).
    max_command: (vx, vy, wz) absolute command limits (m/s, m/s, rad/s) in the heading frame.
    min_vx: lowest (most backward) forward velocity command (m/s), <= 0.
    mass: total robot mass (kg), the default for the CoM force of eq. (5).
    k_xi: diagonal of the DCM gain K_xi of eq. (4) (1/s), all > 0.
    n_preview_steps: footsteps planned ahead of the stance foot (>= 4).
    gravity: magnitude of gravity (m/s^2).
    start_double_support_duration: duration of the first double support after `init`, the weight
      shift from standing to the first stance foot (s). `None`: one step duration.
    blend_duration: time over which a DCM mismatch at a replan (a new command, an early
      touchdown, the start from standing) is blended out (s). `None`: one step duration.
    touchdown_min_progress: share of the swing after which a touchdown contact event ends the
      swing early; earlier contact events are ignored.
    step_adjustment: (sagittal, lateral) gains, along the stance foot's x and y axes, of the DCM
      feedback through step adjustment: in single support the swing target (and the preview
      after it) moves by the measured DCM error projected to touchdown (see `mjx_dcm.step`). 0
      turns an axis off; 1 makes the plan after touchdown start at the projected DCM. Only used
      when `step` is given a measured DCM.
    max_step_adjustment: (sagittal, lateral) limits of that shift (m), >= 0. `None`: half the
      stance width on both axes.
    step_adjustment_omega: natural frequency (rad/s) of the critically damped filter through
      which the swing trajectory follows the shift, so that it stays smooth when the shift jumps.
      `None`: 10 / single_support_duration (95 % settled within half a swing).
  """

  com_height: float
  single_support_duration: float
  double_support_duration: float
  stance_width: float
  swing_height: float
  max_command: tuple[float, float, float]
  min_vx: float
  mass: float
  k_xi: tuple[float, float, float] = (3.0, 3.0, 3.0)
  n_preview_steps: int = 4
  gravity: float = STANDARD_GRAVITY
  start_double_support_duration: float | None = None
  blend_duration: float | None = None
  touchdown_min_progress: float = 0.5
  step_adjustment: tuple[float, float] = (0.0, 0.0)
  max_step_adjustment: tuple[float, float] | None = None
  step_adjustment_omega: float | None = None

  def __post_init__(self):
    # Normalise sequences to tuples of floats so the config stays hashable.
    object.__setattr__(self, "max_command", tuple(float(c) for c in self.max_command))
    object.__setattr__(self, "k_xi", tuple(float(k) for k in self.k_xi))
    object.__setattr__(self, "step_adjustment", tuple(float(k) for k in self.step_adjustment))
    if self.max_step_adjustment is None:
      object.__setattr__(self, "max_step_adjustment", (0.5 * float(self.stance_width),) * 2)
    object.__setattr__(self, "max_step_adjustment",
                       tuple(float(k) for k in self.max_step_adjustment))
    if self.step_adjustment_omega is None:
      t_ss = float(self.single_support_duration)
      # A bad duration is reported by `_validate`.
      object.__setattr__(self, "step_adjustment_omega", 10.0 / t_ss if t_ss > 0 else math.nan)
    if self.start_double_support_duration is None:
      object.__setattr__(self, "start_double_support_duration", self.step_duration)
    if self.blend_duration is None:
      object.__setattr__(self, "blend_duration", self.step_duration)
    self._validate()

  def _validate(self):
    def finite(name):
      v = getattr(self, name)
      if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)):
        raise PlannerConfigError(f"{name} must be a finite number, got {v!r}")
      return float(v)

    for name in ("single_support_duration", "double_support_duration",
                 "start_double_support_duration", "blend_duration"):
      if finite(name) <= 0.0:
        raise PlannerConfigError(f"{name} must be > 0 s, got {getattr(self, name)!r}")
    if finite("gravity") <= 0.0:
      raise PlannerConfigError(f"gravity must be > 0, got {self.gravity!r}")
    if finite("com_height") <= 0.0:
      raise PlannerConfigError(
          f"com_height (Delta z) must be > 0 m for a real b = sqrt(Delta z / g), got "
          f"{self.com_height!r}")
    if finite("stance_width") <= 0.0:
      raise PlannerConfigError(f"stance_width must be > 0 m, got {self.stance_width!r}")
    if finite("swing_height") < 0.0:
      raise PlannerConfigError(f"swing_height must be >= 0 m, got {self.swing_height!r}")
    if finite("mass") <= 0.0:
      raise PlannerConfigError(f"mass must be > 0 kg, got {self.mass!r}")
    if len(self.max_command) != 3 or not all(math.isfinite(c) and c >= 0.0
                                             for c in self.max_command):
      raise PlannerConfigError(
          f"max_command must be three finite limits >= 0 (vx, vy, wz), got {self.max_command!r}")
    if not (finite("min_vx") <= 0.0):
      raise PlannerConfigError(f"min_vx must be <= 0 m/s, got {self.min_vx!r}")
    if len(self.k_xi) != 3 or not all(math.isfinite(k) and k > 0.0 for k in self.k_xi):
      raise PlannerConfigError(
          f"k_xi must be three finite gains > 0 (K_xi positive definite), got {self.k_xi!r}")
    if not isinstance(self.n_preview_steps, (int, np.integer)) or self.n_preview_steps < 4:
      raise PlannerConfigError(
          f"n_preview_steps must be an integer >= 4, got {self.n_preview_steps!r}")
    if finite("step_adjustment_omega") <= 0.0:
      raise PlannerConfigError(
          f"step_adjustment_omega must be > 0 rad/s, got {self.step_adjustment_omega!r}")
    for name in ("step_adjustment", "max_step_adjustment"):
      v = getattr(self, name)
      if len(v) != 2 or not all(math.isfinite(k) and k >= 0.0 for k in v):
        raise PlannerConfigError(
            f"{name} must be two finite values >= 0 (sagittal, lateral), got {v!r}")
    if not 0.0 <= finite("touchdown_min_progress") <= 1.0:
      raise PlannerConfigError(
          f"touchdown_min_progress must be in [0, 1], got {self.touchdown_min_progress!r}")

  # Derived figures -------------------------------------------------------------------------
  @property
  def b(self) -> float:
    """Time constant b = sqrt(Delta z / g) of the DCM dynamics (s)."""
    return math.sqrt(self.com_height / self.gravity)

  @property
  def step_duration(self) -> float:
    """One step: double plus single support (s)."""
    return self.single_support_duration + self.double_support_duration

  @property
  def n_footsteps(self) -> int:
    """Rows of the planner's footstep array: lift-off, stance, and the preview."""
    return self.n_preview_steps + 2

  @property
  def n_waypoints(self) -> int:
    """VRP waypoints of one plan: the double-support start, then two per footstep."""
    return 2 * (self.n_preview_steps + 1) + 1

  # Construction and serialisation ----------------------------------------------------------
  @classmethod
  def from_robot(cls, robot, **overrides) -> "PlannerConfig":
    """Builds the config from a `robots.Robot` (gait metadata, CoM height, mass, gravity).

    A line foot has no centre-of-pressure authority across its line, so in single support only a
    step can correct a lateral DCM error: its `step_adjustment` defaults to (0, 1). A flat foot
    corrects through its CoP (eq. 4) and keeps the nominal footsteps: (0, 0).

    Args:
      robot: a `robots.Robot`.
      **overrides: any field of `PlannerConfig`, replacing the robot's value.

    Raises:
      PlannerConfigError: an override is unknown or the resulting values are out of range.
    """
    gait = robot.gait
    gravity = float(np.linalg.norm(robot.mj_model.opt.gravity))
    fields = dict(
        com_height=float(robot.com_height),
        single_support_duration=float(gait.single_support_duration),
        double_support_duration=float(gait.double_support_duration),
        stance_width=float(gait.stance_width),
        swing_height=float(gait.swing_height),
        max_command=tuple(float(c) for c in gait.max_command),
        min_vx=float(gait.min_vx),
        mass=float(robot.total_mass),
        gravity=gravity if gravity > 0 else STANDARD_GRAVITY,
        step_adjustment=(0.0, 1.0) if robot.foot_type == "line" else (0.0, 0.0),
    )
    unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
      raise PlannerConfigError(f"unknown PlannerConfig fields: {sorted(unknown)}")
    fields.update(overrides)
    return cls(**fields)

  def replace(self, **changes) -> "PlannerConfig":
    """A copy with some fields changed (validated again).

    `start_double_support_duration` and `blend_duration` that were derived from the step
    duration (left at `None`) follow a change of the support durations, and so do a
    `max_step_adjustment` and a `step_adjustment_omega` derived from the stance width and the
    single support.
    """
    if "stance_width" in changes and "max_step_adjustment" not in changes:
      if self.max_step_adjustment == (0.5 * self.stance_width,) * 2:
        changes["max_step_adjustment"] = None
    if "single_support_duration" in changes and "step_adjustment_omega" not in changes:
      if self.step_adjustment_omega == 10.0 / self.single_support_duration:
        changes["step_adjustment_omega"] = None
    if {"single_support_duration", "double_support_duration"} & set(changes):
      for name in ("start_double_support_duration", "blend_duration"):
        if name not in changes and getattr(self, name) == self.step_duration:
          changes[name] = None
    return dataclasses.replace(self, **changes)

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  def to_json(self) -> str:
    """JSON of all fields, to store beside a checkpoint."""
    return json.dumps(self.to_dict(), indent=2)

  @classmethod
  def from_dict(cls, d: Mapping[str, Any]) -> "PlannerConfig":
    return cls(**dict(d))
