"""Tests of the DCM/VRP planner (`mjx_dcm`): closed form, swing polynomials, CoM, DCM control,
footsteps from commands, batching and tracing."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mjx_dcm
import robots

DT = 0.005  # control period (s), 200 Hz


# Fixtures and shared jitted functions --------------------------------------------------------
@functools.lru_cache(maxsize=None)
def _robot_cfg(name):
  robot = robots.load(name)
  return robot, mjx_dcm.PlannerConfig.from_robot(robot)


@functools.lru_cache(maxsize=None)
def _jit_rollout(cfg):
  return jax.jit(functools.partial(mjx_dcm.rollout, cfg))


@functools.lru_cache(maxsize=None)
def _jit_init(cfg):
  return jax.jit(functools.partial(mjx_dcm.init, cfg))


# Jitted once per config and dtype: eager op-by-op dispatch would dominate the test time.
_dcm_at = jax.jit(mjx_dcm.dcm_at)
_plan_footsteps = jax.jit(mjx_dcm.plan_footsteps, static_argnums=(0, 5))
_clip_command = jax.jit(mjx_dcm.clip_command, static_argnums=0)

CHUNK = 100  # ticks per jitted rollout call; one compile per config serves every test length


def _run(name, commands, contact_events=None, init_command=None, dt=DT):
  """Rollout from standing at the home pose. commands: (T, 3); ticks at dt, 2 dt, ..."""
  robot, cfg = _robot_cfg(name)
  feet, yaws = mjx_dcm.standing_feet(robot)
  commands = np.asarray(commands, np.float32)
  n = commands.shape[0]
  init_command = commands[0] if init_command is None else np.asarray(init_command, np.float32)
  state = _jit_init(cfg)(jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32),
                         jnp.float32(0.0), jnp.asarray(init_command))
  if contact_events is None:
    contact_events = np.zeros((n, 2), bool)
  pad = -n % CHUNK
  commands = np.concatenate([commands, np.repeat(commands[-1:], pad, 0)])
  contact_events = np.concatenate([np.asarray(contact_events, bool), np.zeros((pad, 2), bool)])
  times = (dt * np.arange(1, n + pad + 1)).astype(np.float32)
  s, chunks = state, []
  for i in range(0, n + pad, CHUNK):
    sl = slice(i, i + CHUNK)
    s, refs = _jit_rollout(cfg)(s, jnp.asarray(commands[sl]), jnp.asarray(times[sl]),
                                jnp.asarray(contact_events[sl]))
    chunks.append(refs)
  refs = jax.tree.map(lambda *a: np.concatenate([np.asarray(x) for x in a])[:n], *chunks)
  return cfg, state, times[:n], refs


def _constant(command, seconds, dt=DT):
  return np.tile(np.asarray(command, np.float32), (int(round(seconds / dt)), 1))


def _piecewise(segments, dt=DT):
  return np.concatenate([_constant(c, s, dt) for c, s in segments])


@pytest.fixture
def x64():
  with jax.enable_x64(True):
    yield


def _random_plan(rng, n=7):
  vrp = rng.uniform(-0.3, 0.3, (n, 3)) + np.array([0.0, 0.0, 0.8])
  durations = rng.uniform(0.1, 0.6, n - 1)
  return vrp, durations


# Config --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["kangaroo", "h1_2", "bruce"])
def test_config_from_robot(name):
  robot, cfg = _robot_cfg(name)
  g = robot.gait
  assert cfg.com_height == pytest.approx(robot.com_height)
  assert cfg.single_support_duration == pytest.approx(g.single_support_duration)
  assert cfg.double_support_duration == pytest.approx(g.double_support_duration)
  assert cfg.step_duration == pytest.approx(g.step_duration)
  assert cfg.b == pytest.approx(np.sqrt(robot.com_height / 9.81), rel=1e-6)
  assert cfg.mass == pytest.approx(robot.total_mass)
  assert cfg.n_preview_steps >= 4
  assert mjx_dcm.PlannerConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg
  hash(cfg)  # usable as a static jit argument
  slow = cfg.replace(single_support_duration=1.0)
  assert slow.start_double_support_duration == pytest.approx(slow.step_duration)
  assert slow.blend_duration == pytest.approx(slow.step_duration)


@pytest.mark.parametrize("override, match", [
    (dict(single_support_duration=0.0), "single_support_duration"),
    (dict(double_support_duration=-0.1), "double_support_duration"),
    (dict(start_double_support_duration=0.0), "start_double_support_duration"),
    (dict(com_height=-0.8), "real b"),
    (dict(com_height=0.0), "real b"),
    (dict(gravity=-9.81), "gravity"),
    (dict(k_xi=(1.0, 0.0, 1.0)), "k_xi"),
    (dict(n_preview_steps=3), "n_preview_steps"),
    (dict(min_vx=0.1), "min_vx"),
    (dict(max_command=(0.4, -0.1, 0.5)), "max_command"),
    (dict(single_support_duration=float("nan")), "finite"),
    (dict(not_a_field=1.0), "unknown"),
])
def test_config_rejects_bad_input(override, match):
  robot, _ = _robot_cfg("h1_2")
  with pytest.raises(mjx_dcm.PlannerConfigError, match=match):
    mjx_dcm.PlannerConfig.from_robot(robot, **override)


# Closed-form DCM (eqs. 2-3), float64 -------------------------------------------------------
def test_dcm_coefficients_end_values(x64):
  T, b = 0.4, 0.29
  tau = jnp.linspace(0.0, T, 11)
  alpha, beta, gamma = mjx_dcm.dcm_coefficients(T, b, tau)
  np.testing.assert_allclose(alpha + beta + gamma, 1.0, atol=1e-14)
  np.testing.assert_allclose([alpha[-1], beta[-1], gamma[-1]], [0.0, 0.0, 1.0], atol=1e-14)
  np.testing.assert_allclose(gamma[0], np.exp(-T / b), rtol=1e-14)


def test_dcm_at_satisfies_ode(x64):
  rng = np.random.default_rng(0)
  vrp, durations = _random_plan(rng)
  b = 0.29
  f = jax.jit(lambda t: mjx_dcm.dcm_at(vrp, durations, b, t))
  ends = np.cumsum(durations)
  h = 1e-6
  times = rng.uniform(0.0, ends[-1], 200)
  bounds = np.concatenate([[0.0], ends])
  # Keep the finite-difference stencil inside one phase.
  times = times[np.min(np.abs(times[:, None] - bounds[None]), axis=1) > 10 * h]
  assert times.size > 150
  for t in times:
    xi, xi_dot, v = f(t)
    fd = (f(t + h)[0] - f(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(fd, (xi - v) / b, atol=1e-6)
    np.testing.assert_allclose(xi_dot, (xi - v) / b, atol=1e-12)


def test_dcm_at_terminal_condition_and_vrp_interpolation(x64):
  rng = np.random.default_rng(1)
  vrp, durations = _random_plan(rng)
  b = 0.35
  total = durations.sum()
  for t in (total, total + 1.0):
    xi, xi_dot, v = _dcm_at(vrp, durations, b, t)
    np.testing.assert_allclose(xi, vrp[-1], atol=1e-12)
    np.testing.assert_allclose(xi_dot, 0.0, atol=1e-11)
    np.testing.assert_allclose(v, vrp[-1], atol=1e-12)
  starts = np.concatenate([[0.0], np.cumsum(durations)])
  for k in range(len(durations)):
    t = starts[k] + 0.3 * durations[k]
    _, _, v = _dcm_at(vrp, durations, b, t)
    np.testing.assert_allclose(v, vrp[k] + 0.3 * (vrp[k + 1] - vrp[k]), atol=1e-12)


def test_dcm_at_continuous_across_phases(x64):
  rng = np.random.default_rng(2)
  vrp, durations = _random_plan(rng, n=9)
  b = 0.25
  f = jax.jit(lambda t: mjx_dcm.dcm_at(vrp, durations, b, t))
  boundary = mjx_dcm.dcm_boundary_values(jnp.asarray(vrp), jnp.asarray(durations), b)
  eps = 1e-9
  for k, s in enumerate(np.cumsum(durations)[:-1]):
    before, after = f(s - eps), f(s + eps)
    np.testing.assert_allclose(before[0], after[0], atol=1e-7)  # xi
    np.testing.assert_allclose(before[1], after[1], atol=1e-6)  # xi_dot (C1)
    np.testing.assert_allclose(f(s)[0], boundary[k + 1], atol=1e-12)
    np.testing.assert_allclose(f(s)[2], vrp[k + 1], atol=1e-12)


def test_dcm_at_matches_backward_integration(x64):
  """Independent check: RK4 of eq. (2) backward in time from xi(T_end) = v_n."""
  rng = np.random.default_rng(3)
  vrp, durations = _random_plan(rng, n=6)
  b = 0.3
  starts = np.concatenate([[0.0], np.cumsum(durations)])

  def v_of(t):
    k = min(np.searchsorted(starts, t, side="right") - 1, len(durations) - 1)
    s = (t - starts[k]) / durations[k]
    return vrp[k] + s * (vrp[k + 1] - vrp[k])

  def rhs(t, xi):
    return (xi - v_of(t)) / b

  # Integrate each phase separately so RK4 never straddles a VRP kink.
  xi = vrp[-1].copy()
  expected = {starts[-1]: xi.copy()}
  for k in reversed(range(len(durations))):
    n_sub = 400
    h = -durations[k] / n_sub
    t = starts[k + 1]
    for i in range(n_sub):
      t_mid = t + 0.5 * h
      t_end = starts[k] if i == n_sub - 1 else t + h
      k1 = rhs(t - 1e-15, xi)
      k2 = rhs(t_mid, xi + 0.5 * h * k1)
      k3 = rhs(t_mid, xi + 0.5 * h * k2)
      k4 = rhs(t_end + 1e-15, xi + h * k3)
      xi = xi + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
      t = t_end
      if i == n_sub // 2:
        expected[t] = xi.copy()
    expected[starts[k]] = xi.copy()
  for t, want in expected.items():
    np.testing.assert_allclose(_dcm_at(vrp, durations, b, t)[0], want, atol=1e-9)


def test_dcm_at_vmaps_over_time():
  rng = np.random.default_rng(4)
  vrp, durations = _random_plan(rng)
  times = jnp.linspace(0.0, durations.sum(), 33)
  f = jax.jit(lambda t: mjx_dcm.dcm_at(vrp, durations, 0.3, t))
  xi, _, _ = jax.jit(jax.vmap(f))(times)
  assert xi.shape == (33, 3) and xi.dtype == jnp.float32
  for i in (0, 7, 32):
    np.testing.assert_allclose(xi[i], f(times[i])[0], atol=1e-6)


# CoM reference -------------------------------------------------------------------------------
def test_com_update_is_exact_for_linear_dcm(x64):
  b, h = 0.3, 0.05
  x0 = np.array([0.1, -0.2, 0.8])
  xi0, xi1 = np.array([0.2, 0.1, 0.82]), np.array([0.35, 0.0, 0.79])
  # Reference: RK4 with 1000 sub-steps of x_dot = (xi(t) - x) / b.
  x, n = x0.copy(), 1000
  dh = h / n
  xi = lambda s: xi0 + (xi1 - xi0) * s / h
  for i in range(n):
    s = i * dh
    f = lambda s, x: (xi(s) - x) / b
    k1 = f(s, x)
    k2 = f(s + dh / 2, x + dh / 2 * k1)
    k3 = f(s + dh / 2, x + dh / 2 * k2)
    k4 = f(s + dh, x + dh * k3)
    x = x + dh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
  np.testing.assert_allclose(mjx_dcm.com_update(x0, xi0, xi1, h, b), x, atol=1e-12)
  np.testing.assert_allclose(mjx_dcm.com_update(x0, xi0, xi1, 0.0, b), x0, atol=1e-15)


def test_com_converges_to_dcm(x64):
  """x_dot = -(x - xi) / b along a plan that ends at rest: the CoM ends on the final DCM."""
  rng = np.random.default_rng(5)
  vrp, durations = _random_plan(rng)
  b = 0.3
  f = jax.jit(lambda t: mjx_dcm.dcm_at(vrp, durations, b, t)[0])
  total = durations.sum()
  times = np.arange(0.0, total + 12 * b, 0.005)
  x = np.array(f(0.0)) + np.array([0.05, -0.04, 0.02])  # start off the DCM
  xi_prev = f(0.0)
  gaps = []
  for t0, t1 in zip(times[:-1], times[1:]):
    xi = f(t1)
    x = mjx_dcm.com_update(x, xi_prev, xi, t1 - t0, b)
    xi_prev = xi
    gaps.append(float(jnp.linalg.norm(x - xi)))
  assert gaps[-1] < 1e-5
  np.testing.assert_allclose(x, vrp[-1], atol=1e-5)
  # Once the DCM is at rest the gap shrinks like exp(-t / b).
  i0 = int(np.searchsorted(times, total + 1.0))
  i1 = i0 + int(round(3 * b / 0.005))
  assert gaps[i1] / gaps[i0] == pytest.approx(np.exp(-3.0), rel=1e-3)


# Swing polynomial ----------------------------------------------------------------------------
def test_swing_polynomial_boundary_conditions_and_apex(x64):
  p0, p1 = jnp.array([0.1, 0.15, 0.0]), jnp.array([0.4, 0.2, 0.03])
  yaw0, yaw1 = 0.2, -0.1
  T, apex = 0.48, 0.08
  f = jax.jit(lambda tau: mjx_dcm.swing_trajectory(p0, p1, yaw0, yaw1, apex, T, tau))
  pos, vel, acc, yaw, yaw_rate, yaw_acc = f(0.0)
  np.testing.assert_allclose(pos, p0, atol=1e-14)
  np.testing.assert_allclose(np.concatenate([vel, acc, [yaw_rate, yaw_acc]]), 0.0, atol=1e-12)
  assert float(yaw) == pytest.approx(yaw0, abs=1e-14)
  pos, vel, acc, yaw, yaw_rate, yaw_acc = f(T)
  np.testing.assert_allclose(pos, p1, atol=1e-14)
  np.testing.assert_allclose(np.concatenate([vel, acc, [yaw_rate, yaw_acc]]), 0.0, atol=1e-11)
  assert float(yaw) == pytest.approx(yaw1, abs=1e-14)
  pos, vel, *_ = f(T / 2)
  np.testing.assert_allclose(pos, [0.25, 0.175, 0.015 + apex], atol=1e-14)
  assert abs(float(vel[2])) < 0.2  # near the top; exactly zero only for level ends
  # Level ends: the apex is the highest point, at mid-swing.
  q0, q1 = jnp.array([0.0, 0.0, 0.0]), jnp.array([0.3, 0.0, 0.0])
  z = jax.vmap(lambda tau: mjx_dcm.swing_trajectory(q0, q1, 0.0, 0.0, apex, T, tau)[0][2])(
      jnp.linspace(0.0, T, 101))
  assert int(jnp.argmax(z)) == 50 and float(z.max()) == pytest.approx(apex, abs=1e-14)
  assert float(z.min()) >= -1e-15


def test_swing_polynomial_derivatives_match_finite_differences(x64):
  p0, p1 = jnp.array([0.1, 0.15, 0.0]), jnp.array([0.4, 0.2, 0.03])
  T, h = 0.48, 1e-6
  f = jax.jit(lambda tau: mjx_dcm.swing_trajectory(p0, p1, 0.3, 0.6, 0.06, T, tau))
  for tau in np.linspace(0.01, T - 0.01, 13):
    lo, mid, hi = f(tau - h), f(tau), f(tau + h)
    np.testing.assert_allclose((hi[0] - lo[0]) / (2 * h), mid[1], atol=1e-7)
    np.testing.assert_allclose((hi[1] - lo[1]) / (2 * h), mid[2], atol=1e-6)
    np.testing.assert_allclose((hi[3] - lo[3]) / (2 * h), mid[4], atol=1e-7)
    np.testing.assert_allclose((hi[4] - lo[4]) / (2 * h), mid[5], atol=1e-6)


def test_swing_yaw_takes_the_short_way(x64):
  *_, yaw, _, _ = mjx_dcm.swing_trajectory(jnp.zeros(3), jnp.ones(3), 3.1, -3.1, 0.05, 0.4, 0.2)
  assert abs(float(mjx_dcm.wrap_angle(yaw - np.pi))) < 0.05


# DCM tracking law (eqs. 4-5) -----------------------------------------------------------------
def test_dcm_control_numbers():
  _, cfg = _robot_cfg("h1_2")
  ref = mjx_dcm.References(*([None] * len(mjx_dcm.References._fields)))._replace(
      dcm=jnp.array([0.3, 0.05, 0.84]), vrp=jnp.array([0.25, 0.16, 0.84]))
  com = jnp.array([0.27, 0.02, 0.83])
  # Zero error: the reference VRP.
  v, f = mjx_dcm.dcm_control(ref, ref.dcm, com, cfg)
  np.testing.assert_allclose(v, ref.vrp, atol=1e-7)
  np.testing.assert_allclose(f, cfg.mass / cfg.b**2 * (com - ref.vrp), rtol=1e-5)
  e = jnp.array([0.01, -0.02, 0.005])
  v, f = mjx_dcm.dcm_control(ref, ref.dcm + e, com, cfg)
  k = np.array(cfg.k_xi)
  np.testing.assert_allclose(v, ref.vrp + (1 + cfg.b * k) * e, atol=1e-6)
  np.testing.assert_allclose(f, cfg.mass / cfg.b**2 * (com - v), rtol=1e-5)
  # A randomized mass per environment, batched.
  masses = jnp.array([60.0, 70.0])
  batch = jax.tree.map(lambda a: jnp.stack([a, a]), ref)
  _, fb = mjx_dcm.dcm_control(batch, jnp.stack([ref.dcm + e] * 2), jnp.stack([com] * 2), cfg,
                              mass=masses)
  np.testing.assert_allclose(fb[1] / fb[0], 70.0 / 60.0, rtol=1e-5)


def test_dcm_control_closed_loop_error_decays_with_k_xi(x64):
  """With the DCM dynamics (eq. 2) driven by the law (eq. 4), e_xi decays as exp(-K_xi t)."""
  _, cfg = _robot_cfg("kangaroo")
  cfg = cfg.replace(k_xi=(2.0, 4.0, 6.0))
  rng = np.random.default_rng(6)
  vrp, durations = _random_plan(rng)
  b = cfg.b
  ref_at = jax.jit(lambda t: mjx_dcm.dcm_at(vrp, durations, b, t))

  def xi_dot(t, xi):
    r_xi, _, r_v = ref_at(t)
    ref = mjx_dcm.References(*([None] * len(mjx_dcm.References._fields)))._replace(
        dcm=r_xi, vrp=r_v)
    v, _ = mjx_dcm.dcm_control(ref, xi, r_xi, cfg)
    return (xi - v) / b

  e0 = np.array([0.02, -0.01, 0.01])
  xi = np.array(ref_at(0.0)[0]) + e0
  h, t = 0.0005, 0.0
  for _ in range(800):  # Heun's method; the reference is C1, so second order holds.
    k1 = xi_dot(t, xi)
    k2 = xi_dot(t + h, xi + h * k1)
    xi, t = xi + h / 2 * (k1 + k2), t + h
  e = xi - np.array(ref_at(t)[0])
  np.testing.assert_allclose(e, e0 * np.exp(-np.array(cfg.k_xi) * t), rtol=2e-3, atol=1e-7)


# Footsteps -----------------------------------------------------------------------------------
def test_zero_command_steps_in_place():
  _, cfg = _robot_cfg("h1_2")
  pos, yaw = _plan_footsteps(cfg, jnp.array([0.5, -0.163, 0.0]), 0.0, mjx_dcm.RIGHT,
                                    jnp.zeros(3), 4)
  np.testing.assert_allclose(pos[:, 0], 0.5, atol=1e-7)
  np.testing.assert_allclose(pos[:, 1], [0.163, -0.163, 0.163, -0.163], atol=1e-7)
  np.testing.assert_allclose(yaw, 0.0, atol=1e-7)


@pytest.mark.slow
def test_command_clipping_is_reported():
  _, cfg = _robot_cfg("h1_2")
  vx, vy, wz = cfg.max_command
  out, clipped = _clip_command(cfg, jnp.array([1.0, -1.0, 0.1]))
  np.testing.assert_allclose(out, [vx, -vy, 0.1], atol=1e-7)
  assert bool(clipped)
  out, clipped = _clip_command(cfg, jnp.array([-1.0, 0.0, 9.0]))
  np.testing.assert_allclose(out, [cfg.min_vx, 0.0, wz], atol=1e-7)
  assert bool(clipped)
  out, clipped = _clip_command(cfg, jnp.array([0.1, 0.05, -0.2]))
  np.testing.assert_allclose(out, [0.1, 0.05, -0.2], atol=1e-7)
  assert not bool(clipped)
  out, clipped = _clip_command(cfg, jnp.array([np.nan, 0.05, 0.0]))
  np.testing.assert_allclose(out, [0.0, 0.05, 0.0], atol=1e-7)
  assert bool(clipped)
  # In the planner's references.
  cmds = _constant([2.0, 0.0, 0.0], 0.05)
  *_, refs = _run("h1_2", cmds)
  assert refs.command_clipped.all()
  np.testing.assert_allclose(refs.command[-1], [vx, 0.0, 0.0], atol=1e-7)
  *_, refs = _run("h1_2", _constant([0.2, 0.0, 0.0], 0.05))
  assert not refs.command_clipped.any()


def _stride_velocity(cfg, refs):
  """Mean (vx, vy, wz) of the landed footsteps: each foot's stride over two steps, expressed in
  the heading of the footstep between (averaging both feet cancels the turning offsets)."""
  td = np.flatnonzero(refs.touchdown)
  pos = refs.footsteps[td, 1, :2]
  yaw = refs.footstep_yaw[td, 1]
  t_step = cfg.step_duration
  lin, ang = [], []
  for j in range(len(td) - 2):
    c, s = np.cos(yaw[j + 1]), np.sin(yaw[j + 1])
    d = pos[j + 2] - pos[j]
    lin.append(np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) / (2 * t_step))
    ang.append((yaw[j + 2] - yaw[j]) / (2 * t_step))
  n = len(lin) // 2 * 2  # as many left as right strides
  return np.mean(lin[:n], axis=0), float(np.mean(ang[:n])), len(td)


@pytest.mark.parametrize("command", [
    (0.3, 0.0, 0.0),   # forward
    (-0.15, 0.0, 0.0),  # backward
    (0.0, 0.15, 0.0),  # lateral
    (0.0, 0.0, 0.4),   # turning in place
    (0.3, -0.1, 0.4),  # combined
])
def test_mean_footstep_velocity_matches_command(command):
  cfg, _, _, refs = _run("h1_2", _constant(command, 12.0))
  lin, ang, n_steps = _stride_velocity(cfg, refs)
  assert n_steps >= 18
  command = np.asarray(command)
  scale = max(np.linalg.norm(command[:2]), 0.02)
  assert np.linalg.norm(lin - command[:2]) <= 0.05 * scale, (lin, command)
  assert abs(ang - command[2]) <= 0.05 * max(abs(command[2]), 0.05), (ang, command)


# The planner over time -----------------------------------------------------------------------
def test_start_from_standing_is_at_rest():
  robot, cfg = _robot_cfg("h1_2")
  feet, yaws = mjx_dcm.standing_feet(robot)
  cmd = jnp.array([0.3, 0.0, 0.0])
  state = _jit_init(cfg)(jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32), 0.0, cmd)
  centre = feet.mean(0) + [0.0, 0.0, cfg.com_height]
  times = DT * jnp.arange(CHUNK, dtype=jnp.float32)  # the first tick at t = 0
  _, refs = _jit_rollout(cfg)(state, jnp.tile(cmd, (CHUNK, 1)), times,
                              jnp.zeros((CHUNK, 2), bool))
  refs = jax.tree.map(lambda a: np.asarray(a)[0], refs)
  np.testing.assert_allclose(refs.dcm, centre, atol=1e-6)
  np.testing.assert_allclose(refs.com, centre, atol=1e-6)
  np.testing.assert_allclose(refs.vrp, centre, atol=1e-6)
  np.testing.assert_allclose(refs.dcm_dot, 0.0, atol=1e-5)
  np.testing.assert_allclose(refs.com_vel, 0.0, atol=1e-5)
  np.testing.assert_allclose(refs.in_stance, [1.0, 1.0])
  np.testing.assert_allclose(refs.foot_pos, feet, atol=1e-7)
  assert bool(refs.double_support) and float(refs.swing_progress) == 0.0


def test_references_are_consistent_and_continuous():
  """Start, walk, extreme command jumps, stop: xi and v never jump, eq. (2) holds at every tick,
  and the CoM reference obeys x_dot = -(x - xi) / b."""
  _, cfg = _robot_cfg("h1_2")
  mx = np.array(cfg.max_command)
  cmds = _piecewise([(mx * [1, 0, 0], 2.0), (mx * [-0.5, -1, -1], 2.0), (mx, 2.0),
                     ((0, 0, 0), 3.0)])
  cfg, state, t, r = _run("h1_2", cmds)
  b = cfg.b
  np.testing.assert_allclose(r.dcm_dot, (r.dcm - r.vrp) / b, atol=1e-4)
  np.testing.assert_allclose(r.com_vel, (r.dcm - r.com) / b, atol=1e-4)
  assert r.touchdown.sum() >= 14
  # xi is C1: its increments match the trapezoid of xi_dot to float32 precision; a replan jump of
  # even 1 mm would show as 0.2 m/s here.
  fd = np.diff(r.dcm, axis=0) / DT - 0.5 * (r.dcm_dot[1:] + r.dcm_dot[:-1])
  assert np.abs(fd).max() < 0.01
  # xi_dot is continuous too (bounded second derivative) and so is the VRP: its steps are no
  # larger than the VRP's travel in double support.
  feet = r.footsteps[:, 1:3, :2]
  v_speed = np.linalg.norm(feet[:, 1] - feet[:, 0], axis=1).max() / cfg.double_support_duration
  assert np.linalg.norm(np.diff(r.vrp, axis=0), axis=1).max() < 1.2 * v_speed * DT
  xi_ddot_max = (np.linalg.norm(r.dcm_dot, axis=1).max() + v_speed) / b
  assert np.linalg.norm(np.diff(r.dcm_dot, axis=0), axis=1).max() < 1.2 * xi_ddot_max * DT
  # The CoM follows x_dot = (xi - x) / b: trapezoid residual O(dt^2).
  fd = np.diff(r.com, axis=0) / DT - 0.5 * (r.com_vel[1:] + r.com_vel[:-1])
  assert np.abs(fd).max() < 1e-3
  # The first tick continues from the standing state (VRP = DCM = CoM over the feet).
  assert np.linalg.norm(r.vrp[0] - np.asarray(state.com)) < 1.2 * v_speed * DT
  assert np.linalg.norm(r.dcm[0] - np.asarray(state.dcm)) < 1e-4


def test_com_reference_converges_to_perturbed_trajectory():
  """The CoM reference is a stable filter of the DCM: an offset decays exactly as exp(-t / b)."""
  robot, cfg = _robot_cfg("kangaroo")
  feet, yaws = mjx_dcm.standing_feet(robot)
  cmd = jnp.array([0.2, 0.0, 0.1])
  state = _jit_init(cfg)(jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32), 0.0, cmd)
  delta = jnp.array([0.05, -0.03, 0.02])
  cmds = jnp.asarray(_constant(cmd, CHUNK * DT))
  times = DT * jnp.arange(1, cmds.shape[0] + 1, dtype=jnp.float32)
  roll = _jit_rollout(cfg)
  events = jnp.zeros((cmds.shape[0], 2), bool)
  _, r0 = roll(state, cmds, times, events)
  _, r1 = roll(state._replace(com=state.com + delta), cmds, times, events)
  np.testing.assert_allclose(r0.dcm, r1.dcm, atol=1e-7)  # the DCM plan does not depend on x
  gap = np.asarray(r1.com - r0.com)
  want = np.asarray(delta)[None] * np.exp(-np.asarray(times)[:, None] / cfg.b)
  np.testing.assert_allclose(gap, want, atol=2e-6)


def test_swing_foot_over_a_step():
  robot, cfg = _robot_cfg("h1_2")
  cfg_, state, t, r = _run("h1_2", _constant([0.3, 0.0, 0.0], 3.0))
  td = np.flatnonzero(r.touchdown)
  # First cycle: start DS, then SS; touchdowns one step duration apart afterwards.
  first = cfg.start_double_support_duration + cfg.single_support_duration
  assert t[td[0]] == pytest.approx(first, abs=DT)
  np.testing.assert_allclose(np.diff(t[td]), cfg.step_duration, atol=DT * 1.01)
  i0, i1 = td[0], td[1]  # one full cycle
  stance = int(r.stance_side[i0])
  swing = 1 - stance
  ss = np.flatnonzero(~r.double_support[i0:i1]) + i0
  ds = np.flatnonzero(r.double_support[i0:i1]) + i0
  assert len(ds) == pytest.approx(cfg.double_support_duration / DT, abs=1)
  np.testing.assert_array_equal(r.in_stance[ds], 1.0)
  np.testing.assert_array_equal(r.in_stance[ss, stance], 1.0)
  np.testing.assert_array_equal(r.in_stance[ss, swing], 0.0)
  # Stance foot held still; swing foot leaves its old footstep, peaks, lands on the target.
  np.testing.assert_allclose(r.foot_pos[i0:i1, stance], np.broadcast_to(
      r.footsteps[i0, 1], (i1 - i0, 3)), atol=1e-7)
  np.testing.assert_allclose(r.foot_vel[i0:i1, stance], 0.0)
  z = r.foot_pos[ss, swing, 2]
  ground = r.footsteps[i0, 0, 2]
  assert z.max() == pytest.approx(ground + cfg.swing_height, abs=2e-4)
  assert abs(r.swing_progress[ss][np.argmax(z)] - 0.5) < 0.02
  np.testing.assert_allclose(r.foot_pos[i1 - 1, swing], r.footsteps[i0, 2], atol=2e-3)
  np.testing.assert_allclose(r.foot_pos[i1, swing], r.footsteps[i0, 2], atol=1e-6)
  fd = np.diff(r.foot_pos[ss, swing], axis=0) / DT - 0.5 * (r.foot_vel[ss[1:], swing]
                                                             + r.foot_vel[ss[:-1], swing])
  assert np.abs(fd).max() < 5e-3
  fd = np.diff(r.foot_vel[ss, swing], axis=0) / DT - 0.5 * (r.foot_acc[ss[1:], swing]
                                                             + r.foot_acc[ss[:-1], swing])
  assert np.abs(fd).max() < 0.1
  assert np.all(np.diff(r.phase_progress[ss]) > 0) and r.swing_progress[ds].max() == 0.0


def test_early_touchdown_from_contact_event():
  _, cfg = _robot_cfg("h1_2")
  cmds = _constant([0.3, 0.0, 0.0], 2.0)
  cfg, _, t, r_plain = _run("h1_2", cmds)
  ss_start = cfg.start_double_support_duration
  swing = 1 - int(r_plain.stance_side[0])
  events = np.zeros((len(cmds), 2), bool)
  early_time = ss_start + 0.3 * cfg.single_support_duration  # too early: ignored
  touch_time = ss_start + 0.8 * cfg.single_support_duration
  events[np.argmin(np.abs(t - early_time)), swing] = True
  events[np.argmin(np.abs(t - early_time)) + 3, 1 - swing] = True  # stance foot: ignored
  i_touch = int(np.argmin(np.abs(t - touch_time)))
  events[i_touch, swing] = True
  *_, r = _run("h1_2", cmds, contact_events=events)
  assert np.flatnonzero(r.touchdown)[0] == i_touch
  assert np.flatnonzero(r_plain.touchdown)[0] > i_touch
  assert int(r.stance_side[i_touch]) == swing
  fd = np.diff(r.dcm, axis=0) / DT - 0.5 * (r.dcm_dot[1:] + r.dcm_dot[:-1])
  assert np.abs(fd).max() < 0.01  # still continuous


def test_stopping_steps_in_place():
  _, cfg = _robot_cfg("kangaroo")
  cmds = _piecewise([((0.4, 0.0, 0.0), 3.0), ((0.0, 0.0, 0.0), 4.0)])
  cfg, _, t, r = _run("kangaroo", cmds)
  td = np.flatnonzero(r.touchdown)
  after = td[t[td] > 3.0 + 2 * cfg.step_duration]
  landed = r.footsteps[after, 1]
  assert len(after) >= 3
  np.testing.assert_allclose(landed[:, 0], landed[0, 0], atol=1e-5)  # no more progress
  np.testing.assert_allclose(np.abs(landed[:, 1] - landed[:, 1].mean()),
                             0.5 * cfg.stance_width, atol=1e-5)
  # The DCM stays between the feet and stops advancing.
  late = t > t[after[0]]
  assert np.abs(r.dcm[late, 0] - landed[0, 0]).max() < 0.01
  assert np.abs(r.dcm_dot[late, 0]).max() < 0.02


@pytest.mark.slow
def test_vmap_over_commands_equals_python_loop():
  robot, cfg = _robot_cfg("bruce")
  feet, yaws = mjx_dcm.standing_feet(robot)
  feet, yaws = jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32)
  rng = np.random.default_rng(7)
  lim = np.array(cfg.max_command)
  commands = rng.uniform(-1.3, 1.3, (64, 3)).astype(np.float32) * lim  # some beyond the limits
  n_chunks = 2
  events = jnp.zeros((CHUNK, 2), bool)
  chunk_times = [DT * jnp.arange(k * CHUNK + 1, (k + 1) * CHUNK + 1, dtype=jnp.float32)
                 for k in range(n_chunks)]

  init_b = jax.jit(jax.vmap(functools.partial(mjx_dcm.init, cfg), in_axes=(None, None, None, 0)))
  roll_b = jax.jit(jax.vmap(functools.partial(mjx_dcm.rollout, cfg),
                            in_axes=(0, 0, None, None)))
  states = init_b(feet, yaws, 0.0, jnp.asarray(commands))
  cmds_b = jnp.broadcast_to(jnp.asarray(commands)[:, None], (64, CHUNK, 3))
  parts = []
  for times in chunk_times:
    states, refs = roll_b(states, cmds_b, times, events)
    parts.append(refs)
  batched = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *parts)
  assert batched.dcm.shape == (64, n_chunks * CHUNK, 3)
  assert batched.foot_pos.shape == (64, n_chunks * CHUNK, 2, 3)
  assert int(batched.touchdown.sum()) >= 64 * 2
  assert 0 < int(batched.command_clipped[:, 0].sum()) < 64
  # float32 rounding differs between the batched and single programs; it is amplified by 1/b
  # in rates and by 1/b^2 in accelerations.
  atol = {"com_acc": 2e-4, "foot_acc": 2e-4, "foot_yaw_acc": 2e-4, "dcm_dot": 2e-5,
          "com_vel": 2e-5, "foot_vel": 2e-5, "foot_yaw_rate": 2e-5}
  roll = _jit_rollout(cfg)
  for i in range(64):
    state = _jit_init(cfg)(feet, yaws, 0.0, jnp.asarray(commands[i]))
    parts = []
    for times in chunk_times:
      state, refs = roll(state, cmds_b[i], times, events)
      parts.append(refs)
    one = jax.tree.map(lambda *a: np.concatenate(a, axis=0), *parts)
    for name, a, b in zip(one._fields, one, batched):
      np.testing.assert_allclose(b[i], a, rtol=1e-5, atol=atol.get(name, 2e-6),
                                 err_msg=f"{name}, command {i}")


@pytest.mark.slow
def test_changing_commands_does_not_retrace():
  robot, cfg = _robot_cfg("bruce")
  feet, yaws = mjx_dcm.standing_feet(robot)
  traces = []
  planner = mjx_dcm.make_planner(cfg)

  def counted(state, command, t, events):
    traces.append(1)
    return planner.step(state, command, t, events)

  step = jax.jit(counted)
  state = planner.init(jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32))
  touchdowns = 0
  commands = [(0.0, 0.0, 0.0), (0.3, 0.1, -0.2), (5.0, -5.0, 5.0), (-0.2, 0.0, 0.5)]
  for i in range(180):
    command = jnp.asarray(commands[(i // 45) % 4], jnp.float32)
    events = jnp.asarray([i % 7 == 0, i % 5 == 0])
    state, refs = step(state, command, jnp.float32((i + 1) * DT), events)
    touchdowns += int(refs.touchdown)
  assert touchdowns >= 2
  assert len(traces) == 1
  assert step._cache_size() == 1


@pytest.mark.slow
def test_planner_runs_in_float64(x64):
  robot, cfg = _robot_cfg("h1_2")
  feet, yaws = mjx_dcm.standing_feet(robot)
  state = jax.jit(functools.partial(mjx_dcm.init, cfg))(
      jnp.asarray(feet), jnp.asarray(yaws), 0.0, jnp.array([0.2, 0., 0.]))
  assert state.com.dtype == jnp.float64
  cmds = jnp.tile(jnp.array([0.2, 0.0, 0.1]), (300, 1))
  times = DT * jnp.arange(1, 301, dtype=jnp.float64)
  _, r = jax.jit(functools.partial(mjx_dcm.rollout, cfg))(state, cmds, times)
  assert r.dcm.dtype == jnp.float64 and bool(r.touchdown.any())
  np.testing.assert_allclose(r.dcm_dot, (r.dcm - r.vrp) / cfg.b, atol=1e-12)
  fd = np.diff(r.dcm, axis=0) / DT - 0.5 * (r.dcm_dot[1:] + r.dcm_dot[:-1])
  assert np.abs(fd).max() < 2e-3  # O(dt^2 xi''') only; no jumps


@pytest.mark.parametrize("vy_sign", [1.0, -1.0])
def test_side_steps_keep_the_feet_apart(vy_sign):
  """The leading foot steps out, the trailing foot closes to the nominal width: never narrower."""
  _, cfg = _robot_cfg("kangaroo")
  vy = vy_sign * cfg.max_command[1]
  for stance in (mjx_dcm.LEFT, mjx_dcm.RIGHT):
    y0 = 0.5 * cfg.stance_width * (1 if stance == mjx_dcm.LEFT else -1)
    pos, _ = _plan_footsteps(cfg, jnp.array([0.0, y0, 0.0]), 0.0, stance,
                                    jnp.array([0.0, vy, 0.0]), 6)
    ys = np.concatenate([[y0], np.asarray(pos[:, 1])])
    gaps = np.abs(np.diff(ys))
    assert gaps.min() >= cfg.stance_width - 1e-6
    np.testing.assert_allclose((ys[-1] - ys[0]) / (6 * cfg.step_duration), vy, rtol=0.2)
    # Each foot's lateral stride over two steps is exactly 2 vy T.
    np.testing.assert_allclose(np.diff(ys[1::2]), 2 * vy * cfg.step_duration, atol=1e-6)


def test_early_touchdown_keeps_the_dcm_plan():
  """A touchdown shortly before the schedule loads the foot at once but keeps the rhythm: the DCM
  and VRP references are those of the scheduled touchdown (no replan mismatch to blend out)."""
  _, cfg = _robot_cfg("bruce")
  cmds = _constant([0.1, 0.05, 0.0], 2.0)
  cfg, _, t, r_plain = _run("bruce", cmds)
  td = np.flatnonzero(r_plain.touchdown)
  events = np.zeros((len(cmds), 2), bool)
  for i in td:  # every foot reports contact 2 ticks early
    events[i - 2, int(r_plain.stance_side[i])] = True
  *_, r = _run("bruce", cmds, contact_events=events)
  np.testing.assert_array_equal(np.flatnonzero(r.touchdown), td - 2)
  # Only the preview horizon's small mismatch remains, blended from 2 ticks earlier.
  np.testing.assert_allclose(r.dcm, r_plain.dcm, atol=1e-4)
  np.testing.assert_allclose(r.vrp, r_plain.vrp, atol=1e-4)
  early = np.zeros(len(cmds), bool)
  for i in td:
    early[i - 2:i] = True
  np.testing.assert_array_equal(r.in_stance[early], 1.0)  # loaded from the contact on
  np.testing.assert_array_equal(r.in_stance[~early], r_plain.in_stance[~early])


# Step adjustment (DCM feedback through the footsteps) -----------------------------------------
@functools.lru_cache(maxsize=None)
def _jit_step(cfg):
  return jax.jit(functools.partial(mjx_dcm.step, cfg))


def test_step_adjustment_defaults_follow_the_foot_type():
  for name, want in (("bruce", (0.0, 1.0)), ("kangaroo", (0.0, 0.0)), ("h1_2", (0.0, 0.0))):
    _, cfg = _robot_cfg(name)
    assert cfg.step_adjustment == want
    assert cfg.max_step_adjustment == pytest.approx((0.5 * cfg.stance_width,) * 2)
  robot, _ = _robot_cfg("bruce")
  with pytest.raises(mjx_dcm.PlannerConfigError, match="step_adjustment"):
    mjx_dcm.PlannerConfig.from_robot(robot, step_adjustment=(0.0, -1.0))


def test_measured_state_on_the_plan_changes_nothing():
  """Feeding back a measured DCM and feet that equal the references gives the open-loop plan."""
  _, cfg = _robot_cfg("bruce")
  cmds = _piecewise([((0.15, 0.0, 0.3), 1.5), ((0.0, -0.1, 0.0), 1.5)])
  cfg, state, t, r0 = _run("bruce", cmds)
  _, r1 = jax.jit(functools.partial(mjx_dcm.rollout, cfg))(
      state, jnp.asarray(cmds), jnp.asarray(t), jnp.zeros((len(t), 2), bool),
      jnp.asarray(r0.dcm), jnp.asarray(r0.foot_pos))
  assert r0.touchdown.sum() >= 8
  for name, a, b in zip(r0._fields, r0, r1):
    np.testing.assert_allclose(np.asarray(b), a, atol=1e-5, err_msg=name)


@pytest.mark.slow
def test_step_adjustment_shifts_the_footsteps_by_the_projected_error():
  """In single support the swing target and the preview move by
  clip(K e exp(t_touchdown / b) / (1 - alpha)) in the stance foot's frame; none in double
  support."""
  _, cfg = _robot_cfg("bruce")
  cmds = _constant([0.1, 0.0, 0.3], 1.5)
  cfg, state, t, r0 = _run("bruce", cmds)
  td = np.flatnonzero(r0.touchdown)
  k_ss = td[1] + int(round((cfg.double_support_duration + 0.3 * cfg.single_support_duration) / DT))
  k_ds = td[1] + 2
  s, _ = _jit_rollout(cfg)(state, jnp.asarray(cmds[:k_ss]), jnp.asarray(t[:k_ss]),
                           jnp.zeros((k_ss, 2), bool))  # state before tick k_ss
  yaw = float(r0.footstep_yaw[k_ss, 1])
  c, sn = np.cos(yaw), np.sin(yaw)
  rot = np.array([[c, -sn], [sn, c]])
  e_foot = np.array([0.01, 0.004])  # sagittal, lateral
  e = np.concatenate([rot @ e_foot, [0.002]])
  _, r = _jit_step(cfg)(s, cmds[k_ss], t[k_ss], None, jnp.asarray(r0.dcm[k_ss] + e, jnp.float32))
  alpha = float(mjx_dcm.dcm_coefficients(cfg.double_support_duration, cfg.b, 0.0)[0])
  lateral = e_foot[1] * np.exp(float(r0.time_to_touchdown[k_ss]) / cfg.b) / (1.0 - alpha)
  assert 0.005 < lateral < cfg.max_step_adjustment[1]
  want = np.concatenate([rot @ np.array([0.0, lateral]), [0.0]])  # no sagittal gain
  shift = np.asarray(r.footsteps) - r0.footsteps[k_ss]
  np.testing.assert_allclose(shift[:2], 0.0, atol=1e-6)  # lift-off and stance stay
  np.testing.assert_allclose(shift[2:], np.broadcast_to(want, shift[2:].shape), atol=1e-5)
  np.testing.assert_allclose(r.dcm, r0.dcm[k_ss], atol=1e-6)  # the DCM plan is not touched
  # A large error is clipped to the limit.
  _, r = _jit_step(cfg)(s, cmds[k_ss], t[k_ss], None, jnp.asarray(r0.dcm[k_ss] + 10 * e))
  shift = np.asarray(r.footsteps[2] - r0.footsteps[k_ss, 2])
  np.testing.assert_allclose(rot.T @ shift[:2], [0.0, cfg.max_step_adjustment[1]], atol=1e-6)
  # Double support: no shift.
  s, _ = _jit_rollout(cfg)(state, jnp.asarray(cmds[:k_ds]), jnp.asarray(t[:k_ds]),
                           jnp.zeros((k_ds, 2), bool))
  _, r = _jit_step(cfg)(s, cmds[k_ds], t[k_ds], None, jnp.asarray(r0.dcm[k_ds] + e))
  assert bool(r.double_support)
  np.testing.assert_allclose(r.footsteps, r0.footsteps[k_ds], atol=1e-6)


def _line_foot_walk(cfg, seconds, push_time, push):
  """A line-foot LIPM walking on the planner with a lateral push: the DCM obeys eq. (2) exactly,
  with the VRP of eq. (4) (K_xi = cfg.k_xi) except across the stance foot in single support, where
  it stays on the foot. The measured feet are the last tick's references (perfect tracking).

  Returns (lateral DCM error per tick (T,), References over T, traces of the jitted step).
  """
  robot = robots.load("bruce")
  feet, yaws = mjx_dcm.standing_feet(robot)
  traces = []

  def counted(*args):
    traces.append(1)
    return mjx_dcm.step(cfg, *args)

  step = jax.jit(counted)
  state = _jit_init(cfg)(jnp.asarray(feet, jnp.float32), jnp.asarray(yaws, jnp.float32), 0.0)
  b, k = cfg.b, np.asarray(cfg.k_xi)
  xi = np.asarray(state.dcm, np.float64)
  feet_meas = np.asarray(feet, np.float32)
  cmd = jnp.array([0.1, 0.0, 0.0], jnp.float32)
  errors, refs = [], []
  for i in range(1, int(round(seconds / DT)) + 1):
    t = i * DT
    if abs(t - push_time) < 0.5 * DT:
      xi = xi + push
    state, r = step(state, cmd, jnp.float32(t), None, jnp.asarray(xi, jnp.float32),
                    jnp.asarray(feet_meas))
    r = jax.tree.map(np.asarray, r)
    e = xi - r.dcm
    v = r.vrp + (1.0 + b * k) * e
    if not r.double_support:  # a line foot along x: no CoP authority across it
      yaw = r.foot_yaw[r.stance_side]
      lat = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
      v = v - lat * np.dot(v - r.foot_pos[r.stance_side], lat)
    xi = v + np.exp(DT / b) * (xi - v)  # eq. (2) over one tick, VRP held
    errors.append(e[1])
    refs.append(r)
    feet_meas = r.foot_pos
  return np.array(errors), jax.tree.map(lambda *a: np.stack(a), *refs), traces


@pytest.mark.slow
def test_step_adjustment_balances_a_line_foot():
  """Across a line foot a DCM error grows as exp(t / b) in single support; without steps it
  diverges, with step adjustment it is gone a few steps after a push. The swing foot retargets
  without jumps in position or velocity, lands on the shifted target, and the plan after
  touchdown starts near the measured DCM. One trace for the whole run."""
  _, cfg = _robot_cfg("bruce")
  push = np.array([0.0, 0.02, 0.0])
  e_off, *_ = _line_foot_walk(cfg.replace(step_adjustment=(0.0, 0.0)), 2.5, 1.0, push)
  e, r, traces = _line_foot_walk(cfg, 2.5, 1.0, push)
  e_free, r_free, _ = _line_foot_walk(cfg, 2.5, 10.0, push)  # no push
  assert np.abs(e_off[-1]) > 0.2
  t = DT * np.arange(1, len(e) + 1)
  # The push grows until the next touchdown (at most exp(T_ss / b) = 3.8 times), then is gone:
  # what remains is the error of holding the VRP over each tick, reset at every touchdown.
  assert np.abs(e).max() < 3.0 * push[1]
  assert np.abs(e_free).max() < 0.01
  assert np.abs(e - e_free)[t > 2.0].max() < 1e-3
  assert len(traces) == 1
  # The swing foot: continuous, its velocity reference the derivative of its position.
  ss = ~r.double_support
  swing = 1 - r.stance_side
  rows = np.arange(len(t))
  p, v = r.foot_pos[rows, swing], r.foot_vel[rows, swing]
  same = ss[1:] & ss[:-1] & (swing[1:] == swing[:-1])
  fd = (np.diff(p, axis=0) / DT - 0.5 * (v[1:] + v[:-1]))[same]
  assert np.abs(fd).max() < 5e-3
  # No jumps: per tick, position and velocity change about as much as in the nominal swing.
  for name in ("foot_pos", "foot_vel"):
    nominal = np.abs(np.diff(getattr(r_free, name), axis=0)).max()
    assert np.abs(np.diff(getattr(r, name), axis=0)).max() < 1.5 * nominal, name
  # Landing where it was sent, and the new plan is consistent with the DCM.
  td = np.flatnonzero(r.touchdown)
  for i in td:
    np.testing.assert_allclose(r.footsteps[i, 1], r.footsteps[i - 1, 2], atol=2e-3)
  i = td[t[td] > 1.0][0]  # the first touchdown after the push steps out along it
  assert r.footsteps[i, 1, 1] - r_free.footsteps[i, 1, 1] > 0.02
  assert np.abs(e[i - 1]) > 0.02 and np.abs(e[i]) < 0.1 * np.abs(e[i - 1])


@pytest.mark.slow
def test_step_adjustment_under_vmap_equals_loop():
  _, cfg = _robot_cfg("bruce")
  cmds = _constant([0.1, 0.0, 0.2], CHUNK * DT)
  cfg, state, t, r0 = _run("bruce", cmds)
  rng = np.random.default_rng(3)
  offsets = rng.normal(scale=0.01, size=(8, 1, 3)).astype(np.float32)
  dcm = jnp.asarray(r0.dcm[None] + offsets)  # (8, T, 3)
  feet = jnp.broadcast_to(jnp.asarray(r0.foot_pos), (8,) + r0.foot_pos.shape)
  events = jnp.zeros((len(t), 2), bool)
  roll = jax.jit(functools.partial(mjx_dcm.rollout, cfg))
  batched = jax.jit(jax.vmap(functools.partial(mjx_dcm.rollout, cfg),
                             in_axes=(None, None, None, None, 0, 0)))
  _, rb = batched(state, jnp.asarray(cmds), jnp.asarray(t), events, dcm, feet)
  assert float(jnp.abs(rb.footsteps[:, :, 2] - r0.footsteps[None, :, 2]).max()) > 1e-3
  for i in range(8):
    _, ri = roll(state, jnp.asarray(cmds), jnp.asarray(t), events, dcm[i], feet[i])
    np.testing.assert_allclose(rb.footsteps[i], ri.footsteps, atol=1e-5)
    np.testing.assert_allclose(rb.foot_pos[i], ri.foot_pos, atol=1e-5)
    np.testing.assert_allclose(rb.dcm[i], ri.dcm, atol=1e-5)
