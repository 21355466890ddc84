"""Domain randomization of the paper's Table I, scaled by β (β = 1 in training).

Model fields (one draw per env, or per episode with a full auto-reset):

    body_mass     *= U(1 − 0.2β, 1 + 0.5β)   per body; body_inertia scales with it
    dof_frictionloss *= U(1 − 0.5β, 1 + 0.1β) per joint
    dof_damping   *= U(1 − 0.5β, 1 + 0.2β)   per joint
    pair_friction *= U(1 − 0.5β, 1 + 0.1β)   one floor-friction scale per env (U(0.5, 1.1) at β = 1)

Per control step (Algorithm 1 resamples both every step):

    α_decay ~ U(1 − 0.2β, 1)                 motor efficiency: the motors deliver α τ
    Δt_delay ~ U{2, 3, 4} ms                 the base policy's state is this old at the tick
                                             (U(2, 4) ms on the 1 kHz simulation grid)

Sensor noise (additive, on the state the base policy sees):

    torso position N(0, 0.05β) m, torso rotation N(0, 0.05β) rad (a random rotation vector),
    linear velocity N(0, 0.1β) m/s, angular velocity N(0, 0.1β) rad/s,
    joint position N(0, 0.05β) rad, joint velocity N(0, 0.1β) rad/s.

Every scale factor must stay positive, so β lies in [0, `Randomization.max_beta`): [0, 2) for the
ranges above, where friction loss, damping and floor friction reach 0 at β = 2.

`domain_randomize(model, rng)` is the MuJoCo Playground form (a batched `mjx.Model` and its
`in_axes`); the env itself keeps the sampled fields in its state (`ModelParams`) so that the true
model can be rebuilt inside `vmap` and resampled per episode.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from mujoco import mjx


# The multiplicative ranges of Table I: each is a scale factor 1 + β·U(lo, hi) of a quantity that
# must stay positive (a mass, inertia, friction, damping or motor efficiency), which bounds β.
SCALED = ("mass", "frictionloss", "damping", "floor_friction", "efficiency")


@dataclasses.dataclass(frozen=True)
class Randomization:
  """Ranges of Table I at β = 1 (each is scaled by β around its nominal value)."""

  beta: float = 1.0
  mass: tuple = (-0.2, 0.5)  # scale 1 + β·U(lo, hi)
  frictionloss: tuple = (-0.5, 0.1)
  damping: tuple = (-0.5, 0.2)
  floor_friction: tuple = (-0.5, 0.1)
  efficiency: tuple = (-0.2, 0.0)
  delay_ms: tuple = (2, 4)  # inclusive integer range on the 1 kHz grid (not scaled by β)
  noise_torso_pos: float = 0.05
  noise_torso_rot: float = 0.05
  noise_lin_vel: float = 0.1
  noise_ang_vel: float = 0.1
  noise_joint_pos: float = 0.05
  noise_joint_vel: float = 0.1

  def __post_init__(self):
    for name in SCALED:
      lo, hi = getattr(self, name)
      if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"Randomization.{name} must be a finite range (lo, hi) with lo <= hi, "
                         f"got {getattr(self, name)!r}")
    beta_max, limiting = self.max_beta
    if not (math.isfinite(self.beta) and 0 <= self.beta < beta_max):
      reach = (f" (at β = {beta_max:g} the scale factor 1 + β·lo of {', '.join(limiting)} "
               "reaches 0)") if limiting else ""
      raise ValueError(f"beta (β, the randomization strength) must be a finite number in "
                       f"[0, {beta_max:g}), got {self.beta!r}{reach}")
    lo, hi = self.delay_ms
    if not (0 <= lo <= hi <= 5):
      raise ValueError(f"delay_ms must lie within one 5 ms control period, got {self.delay_ms}")

  @property
  def max_beta(self) -> tuple[float, tuple[str, ...]]:
    """(β_max, the ranges that set it): every scale factor 1 + β·U(lo, hi) of `SCALED` stays
    > 0 for 0 <= β < β_max = min over lo < 0 of 1 / (−lo) (inf when no lo is negative)."""
    bounds = {name: -1.0 / getattr(self, name)[0] for name in SCALED if getattr(self, name)[0] < 0}
    if not bounds:
      return math.inf, ()
    beta_max = min(bounds.values())
    return beta_max, tuple(name for name, b in bounds.items() if b == beta_max)


class ModelParams(NamedTuple):
  """The randomized fields of one env's true model."""

  body_mass: jax.Array  # (nbody,)
  body_inertia: jax.Array  # (nbody, 3)
  dof_frictionloss: jax.Array  # (nv,)
  dof_damping: jax.Array  # (nv,)
  pair_friction: jax.Array  # (npair, 5)


def _scale(rng, shape, rng_range, beta):
  lo, hi = rng_range
  return 1.0 + beta * jax.random.uniform(rng, shape, minval=lo, maxval=hi)


def nominal_params(model: mjx.Model) -> ModelParams:
  return ModelParams(model.body_mass, model.body_inertia, model.dof_frictionloss,
                     model.dof_damping, model.pair_friction)


def sample_params(model: mjx.Model, rng: jax.Array, cfg: Randomization,
                  beta: Optional[jax.Array] = None) -> ModelParams:
  """One draw of the model fields of Table I around `model` (the nominal one), at level `beta`
  (default `cfg.beta`; a traced β is not range-checked here, `Randomization` checks it)."""
  k_m, k_f, k_d, k_g = jax.random.split(rng, 4)
  b = cfg.beta if beta is None else beta
  mass_scale = _scale(k_m, model.body_mass.shape, cfg.mass, b)
  mass_scale = mass_scale.at[0].set(1.0)  # the world body
  hinge = jnp.arange(model.nv) >= 6  # the free joint's dofs have no friction or damping to scale
  fl = jnp.where(hinge, _scale(k_f, (model.nv,), cfg.frictionloss, b), 1.0)
  dp = jnp.where(hinge, _scale(k_d, (model.nv,), cfg.damping, b), 1.0)
  floor = _scale(k_g, (), cfg.floor_friction, b)
  pair = model.pair_friction.at[:, :2].multiply(floor)
  return ModelParams(model.body_mass * mass_scale, model.body_inertia * mass_scale[:, None],
                     model.dof_frictionloss * fl, model.dof_damping * dp, pair)


def apply_params(model: mjx.Model, p: ModelParams) -> mjx.Model:
  return model.replace(body_mass=p.body_mass, body_inertia=p.body_inertia,
                       dof_frictionloss=p.dof_frictionloss, dof_damping=p.dof_damping,
                       pair_friction=p.pair_friction)


def domain_randomize(model: mjx.Model, rng: jax.Array, cfg: Randomization = Randomization()):
  """Playground-style: `rng` of shape (B, 2) -> (batched model, in_axes) for `jax.vmap`."""

  @jax.vmap
  def rand(key):
    return sample_params(model, key, cfg)

  p = rand(rng)
  return apply_params(model, p), model_in_axes(model)


def model_in_axes(model: mjx.Model) -> mjx.Model:
  """`jax.vmap` in_axes of a model whose `ModelParams` fields are batched (axis 0), the rest
  shared."""
  return jax.tree.map(lambda _: None, model).replace(
      **{name: 0 for name in ModelParams._fields})


def sample_step(rng: jax.Array, cfg: Randomization, beta: Optional[jax.Array] = None):
  """(α_decay (), delay in 1 ms substeps () int32) for one control step, at level `beta`
  (default `cfg.beta`)."""
  k_a, k_d = jax.random.split(rng)
  lo, hi = cfg.efficiency
  b = cfg.beta if beta is None else beta
  alpha = 1.0 + b * jax.random.uniform(k_a, (), minval=lo, maxval=hi)
  delay = jax.random.randint(k_d, (), cfg.delay_ms[0], cfg.delay_ms[1] + 1)
  return alpha, delay


def _quat_mul(a, b):
  w1, x1, y1, z1 = a
  w2, x2, y2, z2 = b
  return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                    w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _quat_exp(rotvec):
  angle = jnp.linalg.norm(rotvec)
  axis = rotvec / jnp.maximum(angle, 1e-12)
  return jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * axis])


def noisy_state(rng: jax.Array, qpos: jax.Array, qvel: jax.Array, cfg: Randomization,
                beta: Optional[jax.Array] = None):
  """The base policy's view of (qpos (nq,), qvel (nv,)): free joint first, then hinges; the
  noise at level `beta` (default `cfg.beta`)."""
  k = jax.random.split(rng, 6)
  b = cfg.beta if beta is None else beta
  n = lambda key, shape, s: b * s * jax.random.normal(key, shape, qpos.dtype)
  pos = qpos[:3] + n(k[0], (3,), cfg.noise_torso_pos)
  quat = _quat_mul(qpos[3:7], _quat_exp(n(k[1], (3,), cfg.noise_torso_rot)))
  joints = qpos[7:] + n(k[2], qpos[7:].shape, cfg.noise_joint_pos)
  lin = qvel[:3] + n(k[3], (3,), cfg.noise_lin_vel)
  ang = qvel[3:6] + n(k[4], (3,), cfg.noise_ang_vel)
  jv = qvel[6:] + n(k[5], qvel[6:].shape, cfg.noise_joint_vel)
  return jnp.concatenate([pos, quat, joints]), jnp.concatenate([lin, ang, jv])
