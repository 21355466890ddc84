"""The dynamics pytree: MJX and plain MuJoCo agree, Jacobians and J̇q̇ match finite differences,
and the model passed in is the one used."""

import copy
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import robots
import wbc_jax
from wbc_jax import dynamics

FIELDS = tuple(f.name for f in dataclasses.fields(wbc_jax.Dynamics))
MJX_ROBOTS = ("h1_2", "bruce")  # MJX compiles are the slow part: two robots, one per foot type.
ALL_ROBOTS = ("bruce", "h1_2", "kangaroo")


def _random_state(model, rng):
  """Random base pose and velocities, joint angles within their ranges: (qpos (nq,), qvel (nv,))."""
  qpos = model.qpos0.copy()
  qpos[:3] = rng.uniform([-1.0, -1.0, 0.5], [1.0, 1.0, 1.5])
  quat = rng.normal(size=4)
  qpos[3:7] = quat / np.linalg.norm(quat)
  lo, hi = model.jnt_range[1:, 0], model.jnt_range[1:, 1]
  qpos[7:] = rng.uniform(lo, hi)
  qvel = rng.normal(size=model.nv)
  qvel[:3] *= 0.5
  return qpos, qvel


class _MjxFill:
  """`from_mjx(m, forward_mjx(m, d))`, jitted once, in float64 or float32."""

  def __init__(self, robot, x64):
    self.x64 = x64
    self.spec = wbc_jax.DynamicsSpec.from_robot(robot)
    with jax.enable_x64(x64):
      self.model = mjx.put_model(robot.mj_model)
      self.data = mjx.make_data(self.model)
      spec = self.spec
      self._fn = jax.jit(
          lambda m, d: wbc_jax.from_mjx(m, wbc_jax.forward_mjx(m, d), spec))

  def __call__(self, qpos, qvel, model=None):
    with jax.enable_x64(self.x64):
      d = self.data.replace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))
      out = self._fn(self.model if model is None else model, d)
      return jax.tree.map(np.asarray, out)


def _mujoco_fill(robot, qpos, qvel, model=None):
  model = robot.mj_model if model is None else model
  data = mujoco.MjData(model)
  data.qpos[:], data.qvel[:] = qpos, qvel
  wbc_jax.forward_mujoco(model, data)
  return wbc_jax.from_mujoco(model, data, wbc_jax.DynamicsSpec.from_robot(robot))


@pytest.fixture(scope="module", params=MJX_ROBOTS)
def mjx64(request):
  robot = robots.load(request.param)
  return robot, _MjxFill(robot, x64=True)


@pytest.fixture(scope="module", params=MJX_ROBOTS)
def mjx32(request):
  robot = robots.load(request.param)
  return robot, _MjxFill(robot, x64=False)


def _max_err(a, b):
  return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


# Shapes and the spec -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_spec_and_shapes(name):
  robot = robots.load(name)
  m = robot.mj_model
  spec = wbc_jax.DynamicsSpec.from_robot(robot)
  hash(spec)  # static argument of jit
  assert spec.root_body_id == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
  assert np.array_equal(spec.contact_site_ids, robot.contact_site_ids)
  assert all(isinstance(getattr(spec, f.name), (int, tuple)) for f in dataclasses.fields(spec))
  nv, n_c = m.nv, robot.n_contacts_per_foot
  dyn = _mujoco_fill(robot, *_random_state(m, np.random.default_rng(0)))
  shapes = dict(
      qpos=(m.nq,), qvel=(nv,), M=(nv, nv), h=(nv,), qfrc_passive=(nv,),
      contact_pos=(2, n_c, 3), J_contact=(2, n_c, 3, nv), Jdot_qdot_contact=(2, n_c, 3),
      foot_pos=(2, 3), foot_rot=(2, 3, 3), J_foot=(2, 6, nv), Jdot_qdot_foot=(2, 6),
      com=(3,), com_vel=(3,), J_com=(3, nv), Jdot_qdot_com=(3,), mass=(),
      torso_rot=(3, 3), torso_angvel=(3,), J_torso_rot=(3, nv), Jdot_qdot_torso=(3,),
      gravity=(3,))
  assert set(shapes) == set(FIELDS)
  for k, shape in shapes.items():
    assert np.shape(getattr(dyn, k)) == shape, k
    assert np.asarray(getattr(dyn, k)).dtype == np.float64, k
  assert dyn.mass == pytest.approx(float(np.sum(m.body_mass)))  # the world body has no mass


# MJX vs plain MuJoCo ------------------------------------------------------------------------


@pytest.mark.slow
def test_mjx_float64_agrees_with_mujoco(mjx64):
  robot, fill = mjx64
  rng = np.random.default_rng(1)
  worst = 0.0
  for _ in range(3):
    qpos, qvel = _random_state(robot.mj_model, rng)
    ours, ref = fill(qpos, qvel), _mujoco_fill(robot, qpos, qvel)
    for k in FIELDS:
      assert getattr(ours, k).dtype == np.float64, k
      err = _max_err(getattr(ours, k), getattr(ref, k))
      assert err <= 1e-5, (k, err)
      worst = max(worst, err)
  print(f"{robot.name}: max |mjx64 - mujoco| over all fields = {worst:.2e}")
  assert worst <= 1e-8  # in practice round-off only


@pytest.mark.slow
def test_mjx_float32_agrees_with_mujoco(mjx32):
  robot, fill = mjx32
  qpos, qvel = _random_state(robot.mj_model, np.random.default_rng(2))
  ours, ref = fill(qpos, qvel), _mujoco_fill(robot, qpos, qvel)
  worst = 0.0
  for k in FIELDS:
    assert getattr(ours, k).dtype == np.float32, k
    ref_k = np.asarray(getattr(ref, k))
    rel = _max_err(getattr(ours, k), ref_k) / max(1.0, float(np.max(np.abs(ref_k))))
    assert rel <= 1e-4, (k, rel)
    worst = max(worst, rel)
  print(f"{robot.name}: max relative |mjx32 - mujoco| = {worst:.2e}")


# Finite differences ------------------------------------------------------------------------


def _integrate(model, qpos, v, eps):
  q = qpos.copy()
  mujoco.mj_integratePos(model, q, v, eps)
  return q


def _rot_fd(r_plus, r_minus, eps):
  """World angular velocity (..., 3) from rotations at t = +eps and -eps, (..., 3, 3)."""
  a = r_plus @ np.swapaxes(r_minus, -1, -2)  # exp(2 eps [w]x) up to O(eps^3)
  skew = 0.5 * (a - np.swapaxes(a, -1, -2))
  return np.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], axis=-1) / (2 * eps)


def _check_jacobians(fill, model, qpos, qvel, v, eps, tol):
  """Jacobians @ v match central differences of positions/orientations along v."""
  dyn = fill(qpos, qvel)
  plus, minus = fill(_integrate(model, qpos, v, eps), qvel), fill(
      _integrate(model, qpos, v, -eps), qvel)
  fd = lambda k: (getattr(plus, k) - getattr(minus, k)) / (2 * eps)
  pairs = {
      "J_contact": (dyn.J_contact @ v, fd("contact_pos")),
      "J_foot lin": (dyn.J_foot[:, :3] @ v, fd("foot_pos")),
      "J_foot rot": (dyn.J_foot[:, 3:] @ v, _rot_fd(plus.foot_rot, minus.foot_rot, eps)),
      "J_com": (dyn.J_com @ v, fd("com")),
      "J_torso_rot": (dyn.J_torso_rot @ v, _rot_fd(plus.torso_rot, minus.torso_rot, eps)),
  }
  for k, (analytic, numeric) in pairs.items():
    assert _max_err(analytic, numeric) <= tol * (1 + np.max(np.abs(numeric))), k
  # The velocities in the pytree are J @ qvel.
  assert _max_err(dyn.com_vel, dyn.J_com @ qvel) <= 1e-6 * (1 + np.max(np.abs(dyn.com_vel)))
  assert _max_err(dyn.torso_angvel, dyn.J_torso_rot @ qvel) <= 1e-6 * (
      1 + np.max(np.abs(dyn.torso_angvel)))


def _check_jdot_qdot(fill, model, qpos, qvel, eps, tol):
  """J̇q̇ matches (J(q + eps qvel) qvel - J(q - eps qvel) qvel) / (2 eps)."""
  dyn = fill(qpos, qvel)
  plus, minus = fill(_integrate(model, qpos, qvel, eps), qvel), fill(
      _integrate(model, qpos, qvel, -eps), qvel)
  fd = lambda k: (getattr(plus, k) @ qvel - getattr(minus, k) @ qvel) / (2 * eps)
  pairs = {
      "Jdot_qdot_contact": (dyn.Jdot_qdot_contact, fd("J_contact")),
      "Jdot_qdot_foot": (dyn.Jdot_qdot_foot, fd("J_foot")),
      "Jdot_qdot_com": (dyn.Jdot_qdot_com, fd("J_com")),
      "Jdot_qdot_torso": (dyn.Jdot_qdot_torso, fd("J_torso_rot")),
  }
  for k, (analytic, numeric) in pairs.items():
    # J̇q̇ is not small, so a wrong free-joint term would show. (Not for the torso: where it is
    # welded to the base, constant body-frame angular velocity means zero angular acceleration.)
    assert k == "Jdot_qdot_torso" or np.max(np.abs(numeric)) > 1e-2, k
    assert _max_err(analytic, numeric) <= tol * (1 + np.max(np.abs(numeric))), k


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_mujoco_jacobians_and_jdot_match_finite_differences(name):
  robot = robots.load(name)
  m = robot.mj_model
  fill = lambda q, qd: _mujoco_fill(robot, q, qd)
  rng = np.random.default_rng(3)
  for _ in range(3):
    qpos, qvel = _random_state(m, rng)
    _check_jacobians(fill, m, qpos, qvel, rng.normal(size=m.nv), eps=1e-6, tol=1e-6)
    _check_jdot_qdot(fill, m, qpos, qvel, eps=1e-6, tol=1e-6)


@pytest.mark.slow
def test_mjx_jacobians_and_jdot_match_finite_differences(mjx64):
  robot, fill = mjx64
  m = robot.mj_model
  rng = np.random.default_rng(4)
  qpos, qvel = _random_state(m, rng)
  _check_jacobians(fill, m, qpos, qvel, rng.normal(size=m.nv), eps=1e-6, tol=1e-6)
  _check_jdot_qdot(fill, m, qpos, qvel, eps=1e-6, tol=1e-6)


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_gravity_part_of_bias_is_com_jacobian_transpose(name):
  """h(q, 0) = -mass J_com^T g: ties h, J_com, mass and gravity together."""
  robot = robots.load(name)
  qpos, _ = _random_state(robot.mj_model, np.random.default_rng(5))
  dyn = _mujoco_fill(robot, qpos, np.zeros(robot.mj_model.nv))
  expected = -dyn.mass * dyn.J_com.T @ dyn.gravity
  assert _max_err(dyn.h, expected) <= 1e-9 * np.max(np.abs(expected))
  assert np.allclose(dyn.M, dyn.M.T) and np.min(np.linalg.eigvalsh(dyn.M)) > 0
  assert _max_err(dyn.qfrc_passive, 0.0) <= 1e-12 + 1e-9 * np.max(
      np.abs(robot.mj_model.qpos_spring))  # no velocity, no springs: no damping force


# The model passed in is the one used ---------------------------------------------------------


def _randomize(rng, model):
  """Scale factors for the fields the randomization touches (Playground style)."""
  return dict(
      body_mass=rng.uniform(0.8, 1.5, model.nbody),  # body_mass *= U(0.8, 1.5)
      body_inertia=rng.uniform(0.8, 1.5, (model.nbody, 1)),  # body_inertia *= U(0.8, 1.5)
      body_ipos=rng.uniform(0.8, 1.2, (model.nbody, 3)),  # body_ipos *= U(0.8, 1.2)
      dof_armature=rng.uniform(0.5, 2.0, model.nv),  # dof_armature *= U(0.5, 2)
      dof_damping=rng.uniform(0.5, 2.0, model.nv),  # dof_damping *= U(0.5, 2)
  )


@pytest.mark.slow
def test_randomized_models_are_used_under_vmap():
  """Two envs, nominal and randomized model, in one vmapped call: each matches plain MuJoCo on
  its own model, and the randomized one differs from the nominal one."""
  robot = robots.load("h1_2")
  m = robot.mj_model
  rng = np.random.default_rng(6)
  scales = _randomize(rng, m)
  m_rand = copy.deepcopy(m)
  for k, s in scales.items():
    getattr(m_rand, k)[:] *= s
  assert m.body_mass[1] != m_rand.body_mass[1]  # the nominal model is untouched
  qpos, qvel = _random_state(m, rng)
  spec = wbc_jax.DynamicsSpec.from_robot(robot)

  with jax.enable_x64(True):
    mx = mjx.put_model(m)
    batched = {k: jnp.stack([getattr(mx, k), getattr(mx, k) * s]) for k, s in scales.items()}
    mx_batch = mx.replace(**batched)
    in_axes = jax.tree.map(lambda _: None, mx).replace(**{k: 0 for k in scales})
    d = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))
    d_batch = jax.tree.map(lambda x: jnp.stack([x, x]), d)
    fn = jax.jit(jax.vmap(
        lambda mm, dd: wbc_jax.from_mjx(mm, wbc_jax.forward_mjx(mm, dd), spec),
        in_axes=(in_axes, 0)))
    out = jax.tree.map(np.asarray, fn(mx_batch, d_batch))

  nominal, rand = _mujoco_fill(robot, qpos, qvel), _mujoco_fill(robot, qpos, qvel, m_rand)
  for i, ref in enumerate((nominal, rand)):
    for k in FIELDS:
      err = _max_err(getattr(out, k)[i], getattr(ref, k))
      assert err <= 1e-5, (i, k, err)
  for k in ("M", "h", "qfrc_passive", "com", "J_com", "mass"):
    assert _max_err(getattr(rand, k), getattr(nominal, k)) > 1e-3, k
  assert rand.mass == pytest.approx(float(np.sum(m_rand.body_mass)))


def test_dynamics_is_a_pytree_for_jit():
  """A `from_mujoco` result goes through the same jitted function as an MJX one."""
  robot = robots.load("bruce")
  qpos, qvel = _random_state(robot.mj_model, np.random.default_rng(7))
  dyn = _mujoco_fill(robot, qpos, qvel)
  leaves = jax.tree.leaves(dyn)
  assert len(leaves) == len(FIELDS)
  # A joint-space quantity a controller would form: M^-1 (J_com^T f - h).
  f = jax.jit(lambda x: jnp.linalg.solve(x.M, x.J_com.T @ jnp.ones(3) - x.h))
  with jax.enable_x64(True):
    got = np.asarray(f(dyn))
  assert _max_err(got, np.linalg.solve(dyn.M, dyn.J_com.T @ np.ones(3) - dyn.h)) <= 1e-9 * (
      1 + np.max(np.abs(got)))


def test_spec_rejects_models_without_a_single_free_joint():
  robot = robots.load("bruce")
  spec = dynamics.DynamicsSpec.from_robot(robot)
  fixed = dataclasses.replace(robot, mj_model=mujoco.MjModel.from_xml_string(
      "<mujoco><worldbody><body><joint type='hinge'/><geom size='0.1'/></body>"
      "</worldbody></mujoco>"))
  with pytest.raises(ValueError, match="free joint"):
    dynamics.DynamicsSpec.from_robot(fixed)
  assert spec.n_contacts_per_foot == 2


@pytest.mark.slow
def test_mjx_forward_output_gives_the_same_pytree():
  """`from_mjx` also reads a full `mjx.forward` (collision and solver included) correctly."""
  robot = robots.load("bruce")
  spec = wbc_jax.DynamicsSpec.from_robot(robot)
  qpos, qvel = _random_state(robot.mj_model, np.random.default_rng(8))
  qpos[2] = 0.3  # near the floor, so that contacts exist
  with jax.enable_x64(True):
    mx = mjx.put_model(robot.mj_model)
    d = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))
    out = jax.jit(lambda m, d: wbc_jax.from_mjx(m, mjx.forward(m, d), spec))(mx, d)
  ref = _mujoco_fill(robot, qpos, qvel)
  for k in FIELDS:
    assert _max_err(getattr(out, k), getattr(ref, k)) <= 1e-9, k
