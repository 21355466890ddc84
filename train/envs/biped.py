"""The randomized, delayed biped env of the paper's Algorithm 1, on MJX.

For every env (single-env API, `jax.vmap`ped by the training wrappers), each control step
(200 Hz, 5 physics substeps at 1 kHz) does:

1. applies τ_t = clip(τ_b,t + τ_r,t) (residual) or clip(τ_r,t) (direct torque) through the
   motors as α_t · τ_t, for all 5 substeps;
2. after 5 − Δt_delay substeps, takes the noisy state s′ (Table I noise) that the base policy will
   act on: the base torque τ_b,t+1 = π_b(M, s′) is computed on the *nominal* model M from that
   stale, noisy state;
3. finishes the substeps, samples α_t+1 and Δt_delay for the next step, and computes the oracle
   torque τ*_t+1 = π_*(M′, s_t+1) / α_t+1 from the true state on the true, randomized model M′;
4. scores the step with the rewards of Table III and terminates on ‖e_ξ‖ > 0.2 m, a fall or a
   non-finite state.

Steps 2-4 are `train.envs.tick.Tick`, which the plain-MuJoCo replay (`train.replay`) runs too;
this module adds the MJX physics and dynamics. Base and oracle share the planner (time-driven,
replanning on the true foot touchdowns); both run the same `wbc_jax` controller, on different
`Dynamics`. Commands are resampled every 2 s.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Dict, Optional

import jax
import jax.numpy as jnp
from mujoco import mjx
import numpy as np

import mjx_dcm
import robots
from train import config as config_lib
from train.envs import randomize
from train.envs import rewards as rewards_lib
from train.envs import tick as tick_lib
from train.wrappers import State
from wbc_jax import controller
from wbc_jax import dynamics
from wbc_jax import walking

SUBSTEPS = walking.SUBSTEPS
SIM_DT = walking.SIM_DT
CTRL_DT = walking.CTRL_DT

# Fields of the WBC and of the planner that `EnvConfig.wbc_overrides` / `planner_overrides` may
# set: the gains and weights (the rest follows from the robot).
WBC_FIELDS = controller.TUNABLE_FIELDS
PLANNER_FIELDS = tuple(f.name for f in dataclasses.fields(mjx_dcm.PlannerConfig)
                       if f.name not in ("mass", "max_command", "min_vx", "com_height"))
_LOG = logging.getLogger(__name__)

# The physics' MJX implementations (`EnvConfig.impl`).
IMPLS = ("jax", "warp")


def warp_missing() -> Optional[str]:
  """Why MuJoCo Warp cannot run here (its package is missing), or None."""
  try:
    import warp  # pylint: disable=g-import-not-at-top,unused-import
  except ImportError:
    return ("EnvConfig.impl='warp' needs the warp-lang package (pip install warp-lang, or the "
            "project's [warp] extra)")
  return None


def warp_model(mj_model) -> mjx.Model:
  """`mj_model` on MuJoCo Warp. Its solver runs a fixed `opt.iterations` / `opt.ls_iterations`
  (as MJX's JAX implementation does, and as `robots.import_mjcf` caps them), so Warp's printed
  warning for every step that reaches them is turned off; its other overflow warnings (contact
  and constraint pools, bad accelerations) stay on."""
  from mujoco.mjx.third_party import mujoco_warp as mjw  # pylint: disable=g-import-not-at-top
  model = mjx.put_model(mj_model, impl="warp")
  limits = int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
  opt = model.opt._impl  # pylint: disable=protected-access
  _LOG.info("MuJoCo Warp: solver limits %d / %d iterations (no warning when reached)",
            mj_model.opt.iterations, mj_model.opt.ls_iterations)
  return model.replace(opt=model.opt.replace(
      _impl=opt.replace(warn_overflow=int(opt.warn_overflow) & ~limits)))


def warp_data(mj_model, jax_data: mjx.Data, num_envs: int) -> mjx.Data:
  """One env's MuJoCo Warp state for batches of up to `num_envs` envs: Warp pools the contacts
  of all envs, so the pool holds `num_envs` times the per-env contacts that MJX's JAX
  implementation allocates (`jax_data`, of the same model); its constraint rows are per env."""
  impl = jax_data._impl  # pylint: disable=protected-access
  return mjx.make_data(mj_model, impl="warp", naconmax=max(int(impl.ncon), 1) * int(num_envs),
                       njmax=max(int(impl.nefc), 1))


@dataclasses.dataclass(frozen=True)
class EnvConfig:
  """Everything the biped env reads (hashable; saved beside checkpoints).

  Attributes:
    beta: randomization level β of Table I (1 in training); sets `randomization.beta`, and lies
      in [0, `randomization.max_beta`) so that every randomized scale factor stays > 0.
    episode_seconds: episode length (10 s in training, 5 s in the paper's evaluation).
    command_period: s between command draws.
    command_fraction: share of the robot's max |vx|, |vy|, |wz| that commands are drawn from.
    dcm_termination: ‖e_ξ‖ (m) that ends an episode.
    fall_height: share of the home base height under which an episode ends.
    terrain_roughness: m std of a heightfield; 0 = flat plane (the paper's tables).
    randomize_model: draw the model fields of Table I (else the nominal model, noise and delay
      still at β).
    qp_solver: the WBC's QP solver for base and oracle (`wbc_jax.qp.SOLVERS`).
    qp_iterations: interior-point iterations; None: the WBC's default
      (`wbc_jax.controller.default_iterations`).
    contact_model: the WBC's "points" or "wrench"; None: its default for the robot's feet.
    mbc_filter_time_constant: s, MBC's first-order low-pass on its noisy state (`train.envs.mbc`).
    wbc_overrides: (name, value) pairs replacing the WBC's gains and weights (`WBC_FIELDS`) for
      base, oracle and MBC alike, e.g. (("k_xi", 2.0),); () keeps `WBCConfig`'s defaults.
    planner_overrides: (name, value) pairs replacing planner fields (`PLANNER_FIELDS`).
    impl: the physics' MJX implementation: "jax" (XLA) or "warp" (MuJoCo Warp, which needs the
      `warp-lang` package; the planner, both QPs and the controller's dynamics stay on JAX).
    warp_max_envs: with `impl="warp"`, the most envs the env is stepped in at once: Warp keeps
      the contacts of all envs in one pool, sized for this many.
    rewards: Table III.
    randomization: Table I ranges (its beta follows `beta`).
  """

  beta: float = 1.0
  episode_seconds: float = 10.0
  command_period: float = 2.0
  command_fraction: tuple = (0.75, 0.5, 0.5)
  dcm_termination: float = 0.2
  fall_height: float = 0.6
  terrain_roughness: float = 0.0
  randomize_model: bool = True
  qp_solver: str = "auto"
  qp_iterations: Optional[int] = None
  contact_model: Optional[str] = None
  mbc_filter_time_constant: float = 0.005
  wbc_overrides: tuple = dataclasses.field(default=(), metadata={"keys": WBC_FIELDS})
  planner_overrides: tuple = dataclasses.field(default=(), metadata={"keys": PLANNER_FIELDS})
  impl: str = "jax"
  warp_max_envs: int = 16384
  rewards: rewards_lib.RewardConfig = rewards_lib.RewardConfig()
  randomization: randomize.Randomization = dataclasses.field(
      default=randomize.Randomization(), metadata={"derived": {"beta": "beta"}})

  def __post_init__(self):
    for name in ("episode_seconds", "command_period", "dcm_termination"):
      if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
        raise ValueError(f"EnvConfig.{name} must be > 0 and finite, got {getattr(self, name)!r}")
    if len(self.command_fraction) != 3 or not all(0 <= f <= 1 for f in self.command_fraction):
      # Beyond 1, draws would leave the planner's range, which clips them.
      raise ValueError(f"EnvConfig.command_fraction must be three shares in [0, 1] (of the "
                       f"robot's max vx, vy, wz), got {self.command_fraction!r}")
    if self.episode_length < 1:
      raise ValueError(f"EnvConfig.episode_seconds must be at least one control period "
                       f"({CTRL_DT:g} s), got {self.episode_seconds!r}")
    for name in ("terrain_roughness", "mbc_filter_time_constant"):
      if not getattr(self, name) >= 0:
        raise ValueError(f"EnvConfig.{name} must be >= 0, got {getattr(self, name)!r}")
    if self.impl not in IMPLS:
      raise ValueError(f"EnvConfig.impl must be one of {IMPLS}, got {self.impl!r}")
    if (isinstance(self.warp_max_envs, bool) or not isinstance(self.warp_max_envs, int)
        or self.warp_max_envs < 1):
      raise ValueError(f"EnvConfig.warp_max_envs must be an integer >= 1, got "
                       f"{self.warp_max_envs!r}")
    fields = {f.name: f for f in dataclasses.fields(self)}
    for name in ("wbc_overrides", "planner_overrides"):
      object.__setattr__(self, name, config_lib.pairs(getattr(self, name),
                                                      fields[name].metadata["keys"],
                                                      f"EnvConfig.{name}"))
    object.__setattr__(self, "randomization",
                       dataclasses.replace(self.randomization, beta=float(self.beta)))

  @property
  def episode_length(self) -> int:
    return int(round(self.episode_seconds / CTRL_DT))


def _device(x, dtype) -> jax.Array:
  """`x` on the device as `dtype`, converted on the host: converting on the device compiles a
  program per shape (a fraction of a second each on a GPU, at every env's construction)."""
  return jax.device_put(np.asarray(x, dtype))


def parse_wbc_overrides(text: str) -> tuple:
  """A command line's `name=value[,name=value]` as `EnvConfig.wbc_overrides` ("": none).

  Raises:
    ValueError: an item is not name=value, or a name or value `EnvConfig` rejects.
  """
  what = "EnvConfig.wbc_overrides"
  return config_lib.pairs(config_lib.parse_pairs(text, what, sep=","), WBC_FIELDS, what)


class BipedEnv:
  """Algorithm 1 on MJX, with base and oracle torques on device.

  Args:
    robot: a `robots.names()` entry or an MJCF biped's path (`robots.load`).
    config: `EnvConfig`.
    residual: the action is τ_r added to τ_b (BOR, ResRL, IL), else the full torque (OR).
  """

  def __init__(self, robot: str = "h1_2", config: EnvConfig = EnvConfig(),
               residual: bool = True):
    if not isinstance(config, EnvConfig):
      raise TypeError(f"config must be an EnvConfig, got {type(config).__name__}")
    terrain = robots.Terrain() if config.terrain_roughness <= 0 else robots.Terrain(
        kind="hfield", roughness=config.terrain_roughness)
    self.robot = robots.load(robot, terrain)
    self.robot_name = robot
    self.residual = bool(residual)
    self.config = config
    self.mj_model = self.robot.mj_model
    self.mjx_model = mjx.put_model(self.mj_model)
    # The controller's dynamics run MJX's JAX implementation on `mjx_model`; the physics runs
    # `physics_model`, the same model in `config.impl`. Under Warp, `_physics_data` is its
    # home state and `_jax_data` the JAX state the dynamics are computed on; both None on JAX.
    self.physics_model, self._physics_data, self._jax_data = self.mjx_model, None, None
    if config.impl == "warp":
      if why := warp_missing():
        raise ValueError(why)
      self.physics_model = warp_model(self.mj_model)
      self._jax_data = mjx.make_data(self.mjx_model)
      self._physics_data = warp_data(self.mj_model, self._jax_data, config.warp_max_envs)
    wbc = {"qp_solver": config.qp_solver, **dict(config.wbc_overrides)}
    if config.qp_iterations is not None:  # validated by `WBCConfig.for_robot`
      wbc["iterations"] = int(config.qp_iterations)
    if config.contact_model is not None:  # validated by `WBCConfig.for_robot`
      wbc["contact_model"] = str(config.contact_model)
    self.walker = walking.WalkingController.for_robot(
        self.robot, planner_overrides=dict(config.planner_overrides), wbc_overrides=wbc)
    g = self.robot.gait
    frac = np.asarray(config.command_fraction)
    hi = np.asarray(g.max_command) * frac
    self.tick = tick_lib.Tick(
        walker=self.walker, randomization=config.randomization, rewards=config.rewards,
        dcm_termination=float(config.dcm_termination),
        fall_height=float(config.fall_height * self.robot.home_qpos[2]),
        command_period=int(round(config.command_period / CTRL_DT)),
        command_low=_device([g.min_vx * frac[0], -hi[1], -hi[2]], np.float32),
        command_high=_device(hi, np.float32),
        torque_limits=_device(self.robot.torque_limits, np.float32),
        actuated_qpos=_device(self.walker.wbc_cfg.actuated_qpos, np.int32),
        actuated_dofs=_device(self.walker.wbc_cfg.actuated_dofs, np.int32))
    self.home_qpos = _device(self.robot.home_qpos, np.float32)
    nu = self.mj_model.nu
    self._obs_size = 4 * nu + 3 + 6
    self._priv_size = self._obs_size + 3 + 3 + 3 * nu + 3 + 6

  # Env contract --------------------------------------------------------------------------
  @property
  def action_size(self) -> int:
    return self.mj_model.nu

  @property
  def observation_size(self) -> Dict[str, tuple]:
    return {"state": (self._obs_size,), "privileged_state": (self._priv_size,)}

  @property
  def action_scale(self) -> jax.Array:
    return self.tick.torque_limits

  @property
  def dt(self) -> float:
    return CTRL_DT

  @property
  def randomization(self) -> randomize.Randomization:
    return self.config.randomization

  @property
  def max_batch(self) -> Optional[int]:
    """The most envs one batch may hold (`EnvConfig.warp_max_envs` under Warp), or None."""
    return None if self._physics_data is None else self.config.warp_max_envs

  # Engine ----------------------------------------------------------------------------------
  def true_model(self, params: randomize.ModelParams) -> mjx.Model:
    """The randomized model in MJX's JAX implementation (the oracle's dynamics)."""
    return randomize.apply_params(self.mjx_model, params)

  def true_physics_model(self, params: randomize.ModelParams) -> mjx.Model:
    """The randomized model in the physics' implementation (`EnvConfig.impl`)."""
    if self._physics_data is None:
      return self.true_model(params)
    return randomize.apply_params(self.physics_model, params)

  def dynamics(self, model: mjx.Model, data: mjx.Data, qpos, qvel) -> dynamics.Dynamics:
    """The controller's `Dynamics` of `model` (JAX implementation) at (qpos, qvel); `data` is
    the physics' state (under Warp, its qpos and qvel are all that is read)."""
    if self._physics_data is not None:
      data = self._jax_data
    d = dynamics.forward_mjx(model, data.replace(qpos=qpos, qvel=qvel))
    return dynamics.from_mjx(model, d, self.walker.spec)

  def dynamics_pair(self, params: randomize.ModelParams, data: mjx.Data, qpos, qvel, qpos_n,
                    qvel_n) -> tuple:
    """(dyn_true, dyn_base): the true model M′ (`params`) at the true state (qpos, qvel) and
    the nominal model at the base policy's view (qpos_n, qvel_n), from one forward pass
    vmapped over the pair. The two models differ only in `ModelParams`' fields, so the pass is
    traced (and compiled) once rather than twice; the numbers are those of two `dynamics`
    calls."""
    nominal = randomize.nominal_params(self.mjx_model)
    pair = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, nominal)
    models = randomize.apply_params(self.mjx_model, pair)
    in_axes = (randomize.model_in_axes(self.mjx_model), None, 0, 0)
    dyn = jax.vmap(self.dynamics, in_axes=in_axes)(
        models, data, jnp.stack([qpos, qpos_n]), jnp.stack([qvel, qvel_n]))
    return jax.tree.map(lambda x: x[0], dyn), jax.tree.map(lambda x: x[1], dyn)

  def physics(self, model: mjx.Model, data: mjx.Data, n_before: jax.Array):
    """`SUBSTEPS` MJX steps holding `data.ctrl`: (data, qpos, qvel), the state after substep
    `n_before` (the base policy's observation) beside the final one."""

    def substep(i, carry):
      d, q_obs, v_obs = carry
      d = mjx.step(model, d)
      take = i + 1 == n_before
      return d, jnp.where(take, d.qpos, q_obs), jnp.where(take, d.qvel, v_obs)

    return jax.lax.fori_loop(0, SUBSTEPS, substep, (data, data.qpos, data.qvel))

  def home_data(self, model: mjx.Model) -> mjx.Data:
    """The physics' state at the home pose (`model`: the JAX model; under Warp, its data)."""
    if self._physics_data is not None:
      return self._physics_data.replace(qpos=self.home_qpos)
    return mjx.make_data(model).replace(qpos=self.home_qpos)

  # reset / step ----------------------------------------------------------------------------
  def reset(self, rng: jax.Array, beta: Optional[jax.Array] = None) -> State:
    """An episode's first state, drawn at randomization level `beta` (Table I; default
    `config.beta`). A traced β serves every level with one program (an evaluation's β sweep);
    it is kept in `info["beta"]` for the episode's steps, and must lie where
    `EnvConfig(beta=...)` accepts it."""
    with jax.default_matmul_precision("highest"):  # no TF32 in physics, dynamics or the QPs
      return self._reset(rng, beta)

  def step(self, state: State, action: jax.Array) -> State:
    """One control step of Algorithm 1; `action` is τ_r (residual) or τ (direct), (nu,) Nm."""
    with jax.default_matmul_precision("highest"):
      info = state.info
      clock = self.tick.next_clock(info)
      model = self.true_model(info["model_params"])
      tau = self.tick.torque(action, info["base_torque"], self.residual)
      data = state.data.replace(ctrl=info["alpha"] * tau)
      data, q_obs, v_obs = self.physics(self.true_physics_model(info["model_params"]), data,
                                        SUBSTEPS - info["delay"])
      return self.finish_step(state, clock, model, data, q_obs, v_obs, tau)

  def _reset(self, rng: jax.Array, beta: Optional[jax.Array] = None) -> State:
    k_model, clock = self.tick.first_clock(rng, beta)
    params = (randomize.sample_params(self.mjx_model, k_model, self.randomization, clock.beta)
              if self.config.randomize_model else randomize.nominal_params(self.mjx_model))
    model = self.true_model(params)
    data = self.home_data(model)
    qpos_n, qvel_n = self.tick.observe(clock.k_noise, data.qpos, data.qvel, clock.beta)
    dyn_true, dyn_base = self.dynamics_pair(params, data, data.qpos, data.qvel, qpos_n, qvel_n)
    planner = self.walker.init(dyn_true, 0.0)
    zeros = jnp.zeros((self.action_size,))
    out = self.tick(clock, planner, dyn_true, dyn_base, params.pair_friction[:, 0], data.qpos,
                    data.qvel, qpos_n, qvel_n, zeros, zeros, zeros, jnp.bool_(True))
    info = {"model_params": params, **out.info(clock, zeros)}
    metrics = {k: jnp.zeros(()) for k in tick_lib.METRICS}
    return State(data=data, obs=out.obs, reward=jnp.zeros(()), done=jnp.zeros(()),
                 metrics=metrics, info=info)

  def finish_step(self, state: State, clock: tick_lib.Clock, model: mjx.Model, data: mjx.Data,
                  q_obs, v_obs, tau, dyn_plan: Optional[dynamics.Dynamics] = None) -> State:
    """The tick that ends a control step, after its physics: `data` is the true state at the
    tick, (q_obs, v_obs) the one the base policy observes, `tau` the torque just applied.

    The planner advances on the true state, unless `dyn_plan` gives the state it sees instead
    (MBC's filtered estimate)."""
    info = state.info
    finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
    qpos_n, qvel_n = self.tick.observe(clock.k_noise, q_obs, v_obs, clock.beta)
    dyn_true, dyn_base = self.dynamics_pair(info["model_params"], data, data.qpos, data.qvel,
                                            qpos_n, qvel_n)
    # A non-finite state must not leak: the episode ends here, on a clean standing state.
    data = data.where(~finite, self.home_data(model))
    out = self.tick(clock, info["planner"], dyn_true, dyn_base,
                    info["model_params"].pair_friction[:, 0], data.qpos, data.qvel, qpos_n,
                    qvel_n, tau, info["last_torque"], info["oracle_torque"], finite,
                    dyn_plan=dyn_plan)
    return state.replace(data=data, obs=out.obs, reward=out.reward, done=out.terminated,
                         metrics=out.metrics, info={**info, **out.info(clock, tau)})
