"""A parametric serial-chain biped authored with `mujoco.MjSpec`.

Each robot module (`kangaroo.py`, `h1_2.py`, `bruce.py`) fills a `BipedParams` from its robot's
public description; this module turns it into an MJCF model that MJX runs fast:

* one free-floating base (the pelvis), a rigid torso (arms lumped into it), two serial legs;
* torque-controlled `motor` actuators with `ctrlrange` = the torque limits;
* joint ranges, armature, damping and friction loss (so randomization has something to scale);
* inertias set explicitly (capsules and boxes are visuals only, no collisions);
* feet touch the floor through small spheres at the sole's contact points, as explicit
  `<pair>`s with the floor (4 per flat foot, 2 per line foot), and nothing else collides;
* sites at the sole centre (foot frame), each contact point, the torso and the IMU;
* a `home` keyframe standing with both soles flat, penetrating the floor by `HOME_PENETRATION`;
* a 1 ms timestep, and a floor that is a plane at z = 0, or a heightfield (`Terrain`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import mujoco
import numpy as np

CONTACT_RADIUS = 0.005  # m, radius of the foot contact spheres
HOME_PENETRATION = 0.0005  # m, the home keyframe presses each contact sphere this far in
# The Newton solver's iteration and line-search limits: MJX runs a batch of envs until the
# slowest converges or reaches them (`robots.import_mjcf` caps an imported model's at these).
SOLVER_ITERATIONS = 8
SOLVER_LS_ITERATIONS = 8


@dataclasses.dataclass(frozen=True)
class Link:
  """One leg link and the hinge that moves it, given for the LEFT leg.

  The right leg mirrors y of `pos` and `com`. Joints with `mirror_range` (roll and yaw) get the
  range (-hi, -lo) on the right, so the same angle means the mirrored motion.
  """

  name: str
  pos: tuple[float, float, float]  # joint/body origin in the parent body frame (m)
  axis: tuple[float, float, float]
  range: tuple[float, float]  # rad
  torque: float  # Nm, actuator limit
  mass: float  # kg
  com: tuple[float, float, float]  # CoM in this body's frame (m)
  box: tuple[float, float, float]  # full box dimensions for the inertia estimate (m)
  mirror_range: bool = False
  armature: float = 0.01  # kg m^2, reflected rotor inertia
  damping: float = 0.5  # Nm s/rad
  frictionloss: float = 0.2  # Nm


@dataclasses.dataclass(frozen=True)
class Terrain:
  """Floor description: a flat plane (default) or a heightfield.

  Attributes:
    kind: "plane" or "hfield".
    size: hfield half extents (x, y) in m.
    max_height: hfield elevation range (m): MuJoCo's hfield size[2].
    resolution: hfield grid points per side.
    roughness: std of the random elevation (m) for `hfield`, 0 for a flat heightfield.
    seed: rng seed of the elevation.
  """

  kind: str = "plane"
  size: tuple[float, float] = (10.0, 10.0)
  max_height: float = 0.1
  resolution: int = 128
  roughness: float = 0.0
  seed: int = 0


@dataclasses.dataclass(frozen=True)
class BipedParams:
  """Figures of one biped. Lengths in m, masses in kg, torques in Nm."""

  name: str
  base_mass: float
  base_com: tuple[float, float, float]
  base_box: tuple[float, float, float]
  torso_pos: tuple[float, float, float]  # torso origin in the base frame
  torso_mass: float  # arms lumped in
  torso_com: tuple[float, float, float]
  torso_box: tuple[float, float, float]  # inertia estimate and visual
  head_radius: float  # visual sphere on top of the torso box (sets the standing height)
  legs: Sequence[Link]  # hip to ankle, LEFT leg
  foot_x: tuple[float, float]  # contact points' x (heel, toe) in the foot frame origin below the ankle
  foot_y: tuple[float, ...]  # contact points' y: (-w/2, +w/2) for flat, (0.0,) for a line foot
  sole_depth: float  # sole below the last joint's axis
  foot_mass_box: tuple[float, float, float]  # foot visual box dimensions
  home_joints: dict  # link name -> angle (same for both legs)
  floor_friction: float = 1.0


def _inertia(mass, box):
  x, y, z = box
  return [mass / 12 * (y * y + z * z), mass / 12 * (x * x + z * z), mass / 12 * (x * x + y * y)]


def _mirror(v, side):
  return (v[0], -v[1], v[2]) if side == "right" else tuple(v)


def _add_floor(spec: mujoco.MjSpec, terrain: Terrain, friction: float):
  if terrain.kind == "plane":
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
                            friction=[friction, 0.005, 0.0001], rgba=[0.45, 0.5, 0.55, 1],
                            contype=0, conaffinity=0)
  elif terrain.kind == "hfield":
    n = terrain.resolution
    spec.add_hfield(name="terrain", nrow=n, ncol=n,
                    size=[terrain.size[0], terrain.size[1], terrain.max_height, 0.05],
                    userdata=hfield_elevation(terrain).ravel().tolist())
    # The floor's mean level sits at z = 0: the geom is lowered by half the elevation range
    # and the elevation data (set after compiling) is centred on 0.5.
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
                            pos=[0, 0, -0.5 * terrain.max_height],
                            friction=[friction, 0.005, 0.0001], rgba=[0.45, 0.5, 0.55, 1],
                            contype=0, conaffinity=0)
  else:
    raise ValueError(f"unknown terrain kind {terrain.kind!r}; expected 'plane' or 'hfield'")


def hfield_elevation(terrain: Terrain) -> np.ndarray:
  """Elevation data in [0, 1] (MuJoCo's convention), smooth noise of std `roughness`."""
  n = terrain.resolution
  rng = np.random.default_rng(terrain.seed)
  z = rng.normal(size=(n, n))
  # Smooth over ~3 cells so a foot sees slopes, not spikes.
  k = np.array([1.0, 2.0, 3.0, 2.0, 1.0])
  k /= k.sum()
  for ax in (0, 1):
    z = np.apply_along_axis(lambda r: np.convolve(r, k, mode="same"), ax, z)
  z = z / max(z.std(), 1e-9) * terrain.roughness
  return np.clip(0.5 + z / terrain.max_height, 0.0, 1.0)


def build_spec(p: BipedParams, terrain: Terrain = Terrain()) -> mujoco.MjSpec:
  """Builds the MjSpec (no keyframe yet; see `compile_model`)."""
  spec = mujoco.MjSpec()
  spec.modelname = p.name
  spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
  spec.compiler.autolimits = True
  spec.compiler.degree = False  # all angles here are in rad
  opt = spec.option
  opt.timestep = 0.001
  opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
  opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
  opt.solver = mujoco.mjtSolver.mjSOL_NEWTON
  opt.iterations = SOLVER_ITERATIONS
  opt.ls_iterations = SOLVER_LS_ITERATIONS
  spec.visual.global_.offwidth = 640
  spec.visual.global_.offheight = 480

  _add_floor(spec, terrain, p.floor_friction)
  spec.worldbody.add_light(name="sun", pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)

  def visual(body, **kw):
    body.add_geom(contype=0, conaffinity=0, group=1, mass=0, **kw)

  base = spec.worldbody.add_body(name="pelvis", pos=[0, 0, 1.0])
  base.add_freejoint(name="root")
  base.mass, base.ipos, base.inertia = p.base_mass, list(p.base_com), _inertia(p.base_mass, p.base_box)
  base.explicitinertial = True
  visual(base, type=mujoco.mjtGeom.mjGEOM_BOX, size=[s / 2 for s in p.base_box],
         pos=list(p.base_com), rgba=[0.3, 0.3, 0.35, 1])
  base.add_site(name="imu", pos=[0, 0, 0], size=[0.01, 0, 0])

  torso = base.add_body(name="torso", pos=list(p.torso_pos))
  torso.mass, torso.ipos = p.torso_mass, list(p.torso_com)
  torso.inertia = _inertia(p.torso_mass, p.torso_box)
  torso.explicitinertial = True
  visual(torso, type=mujoco.mjtGeom.mjGEOM_BOX, size=[s / 2 for s in p.torso_box],
         pos=[p.torso_com[0], 0, p.torso_box[2] / 2], rgba=[0.6, 0.6, 0.65, 1])
  if p.head_radius > 0:
    visual(torso, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[p.head_radius, 0, 0],
           pos=[0, 0, p.torso_box[2] + p.head_radius], rgba=[0.8, 0.8, 0.85, 1])
  torso.add_site(name="torso", pos=[0, 0, 0], size=[0.01, 0, 0])

  for side in ("left", "right"):
    parent = base
    color = [0.2, 0.45, 0.8, 1] if side == "left" else [0.8, 0.4, 0.2, 1]
    for i, link in enumerate(p.legs):
      body = parent.add_body(name=f"{side}_{link.name}_link", pos=list(_mirror(link.pos, side)))
      lo, hi = link.range
      rng = (-hi, -lo) if (side == "right" and link.mirror_range) else (lo, hi)
      jname = f"{side}_{link.name}"
      body.add_joint(name=jname, type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(link.axis),
                     range=list(rng), armature=link.armature, damping=link.damping,
                     frictionloss=link.frictionloss)
      body.mass, body.ipos = link.mass, list(_mirror(link.com, side))
      body.inertia = _inertia(link.mass, link.box)
      body.explicitinertial = True
      spec.add_actuator(name=jname, target=jname, trntype=mujoco.mjtTrn.mjTRN_JOINT,
                        ctrlrange=[-link.torque, link.torque], ctrllimited=True,
                        gear=[1, 0, 0, 0, 0, 0])
      # Visual capsule from this joint to the next one.
      nxt = p.legs[i + 1].pos if i + 1 < len(p.legs) else (0, 0, -p.sole_depth)
      nxt = _mirror(nxt, side)
      if np.linalg.norm(nxt) > 1e-3:
        visual(body, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.02 * max(1, p.base_mass / 10) ** 0.3, 0, 0],
               fromto=[0, 0, 0, *nxt], rgba=color)
      parent = body
    _add_foot(spec, parent, p, side, color)
  return spec


def _add_foot(spec, ankle, p: BipedParams, side, color):
  """Sole visual, contact spheres with their pairs, and sites, on the last leg link."""
  z_sole = -p.sole_depth
  x_heel, x_toe = p.foot_x
  xc = 0.5 * (x_heel + x_toe)
  fb = p.foot_mass_box
  ankle.add_geom(contype=0, conaffinity=0, group=1, mass=0, type=mujoco.mjtGeom.mjGEOM_BOX,
                 size=[fb[0] / 2, fb[1] / 2, fb[2] / 2], pos=[xc, 0, z_sole + fb[2] / 2], rgba=color)
  ankle.add_site(name=f"{side}_foot", pos=[xc, 0, z_sole], size=[0.01, 0, 0])
  k = 0
  for x in (x_toe, x_heel):
    for y in p.foot_y:
      y = -y if side == "right" else y
      g = f"{side}_foot_c{k}"
      ankle.add_geom(name=g, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[CONTACT_RADIUS, 0, 0],
                     pos=[x, y, z_sole + CONTACT_RADIUS], contype=0, conaffinity=0, mass=0,
                     group=2, rgba=[0.1, 0.1, 0.1, 1])
      ankle.add_site(name=g, pos=[x, y, z_sole], size=[0.005, 0, 0])
      spec.add_pair(name=f"{g}_floor", geomname1="floor", geomname2=g, condim=3,
                    friction=[p.floor_friction, p.floor_friction, 0.005, 0.0001, 0.0001])
      k += 1


def contact_names(p: BipedParams, side: str) -> list[str]:
  n = 2 * len(p.foot_y)
  return [f"{side}_foot_c{k}" for k in range(n)]


def home_qpos(model: mujoco.MjModel, p: BipedParams) -> np.ndarray:
  """Standing configuration: `home_joints` on both legs, soles flat, pressed in slightly."""
  data = mujoco.MjData(model)
  qpos = model.qpos0.copy()
  for side in ("left", "right"):
    for link in p.legs:
      ang = p.home_joints.get(link.name, 0.0)
      jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{side}_{link.name}")
      qpos[model.jnt_qposadr[jid]] = ang
  data.qpos[:] = qpos
  mujoco.mj_kinematics(model, data)
  sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n)
           for s in ("left", "right") for n in contact_names(p, s)]
  z = data.site_xpos[sites, 2]
  if np.ptp(z) > 1e-6:
    raise ValueError(f"{p.name}: home joints do not leave the soles flat (spread {np.ptp(z):.2e} m)")
  qpos[2] -= z.min() + HOME_PENETRATION
  # Centre the feet under the origin in x, y so that the robot starts at the world origin.
  feet = data.site_xpos[sites, :2].mean(axis=0)
  qpos[0] -= feet[0]
  qpos[1] -= feet[1]
  return qpos


def _max_elevation_near_origin(model, terrain: Terrain, radius: float) -> float:
  n = terrain.resolution
  elev = model.hfield_data.reshape(n, n) * terrain.max_height - 0.5 * terrain.max_height
  xs = np.linspace(-terrain.size[0], terrain.size[0], n)
  ys = np.linspace(-terrain.size[1], terrain.size[1], n)
  near = (np.abs(ys)[:, None] <= radius) & (np.abs(xs)[None, :] <= radius)
  return float(max(elev[near].max(), 0.0))


def compile_model(p: BipedParams, terrain: Terrain = Terrain()) -> mujoco.MjModel:
  """Compiles the biped with its `home` keyframe (and heightfield data, if any)."""
  spec = build_spec(p, terrain)
  model = spec.compile()
  q = home_qpos(model, p)
  if terrain.kind == "hfield":
    # Rest the feet on the terrain: lift by the highest elevation near the origin.
    q[2] += _max_elevation_near_origin(model, terrain, radius=0.5)
  spec.add_key(name="home", qpos=q.tolist(), qvel=[0.0] * model.nv, ctrl=[0.0] * model.nu)
  return spec.compile()
