"""One evaluator, for training (Brax-style evaluations of the mean action) and `train.evaluate`.

`make_evaluator(env, policy, num_episodes, episode_length)` runs `num_episodes` episodes of a
single env, batched, for `episode_length` control steps with no auto-reset: an episode counts
until its first `done`, and a finished episode restarts from its first state, masked out (its
steps no longer count, and a fallen robot would otherwise keep the batch's contact solver at its
iteration limit). Jitted once; it returns every episode's sums (`Episodes`), from which
`training_metrics` and `paper_metrics` summarize.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from train import networks as networks_lib
from train import wrappers


class Policy(NamedTuple):
  """What acts in an evaluation.

  Attributes:
    init: `() -> carry` of one episode at its start (`()` for a memoryless policy).
    step: `(params, carry, state) -> (carry, action)` for one env's `State`.
  """
  init: Callable[[], Any]
  step: Callable[[Any, Any, Any], Any]


class Episodes(NamedTuple):
  """Per-episode results, each (E,).

  Attributes:
    steps: control steps each episode ran (its terminating step included).
    terminated: 1.0 where the episode ended within `episode_length` steps.
    reward: summed reward.
    metrics: every scalar env metric, summed over the steps each episode ran.
    qpos: (E, T, nq) the true qpos at each step, with `record_qpos` (else None).
    trace: `record(state, next_state)` of every step, each leaf (E, T, ...), unmasked: the steps
      after an episode's end are those of its restart (else None).
  """
  steps: jax.Array
  terminated: jax.Array
  reward: jax.Array
  metrics: Dict[str, jax.Array]
  qpos: Optional[jax.Array] = None
  trace: Any = None


def actor_policy(networks: networks_lib.PPONetworks) -> Policy:
  """The deterministic (mean) action of the actor; params = (policy params, normalizer)."""
  clip = networks.config.obs_clip

  def step(params, carry, state):
    policy_params, normalizer = params
    obs = networks_lib.normalize(normalizer["state"], state.obs["state"], clip)
    carry, mean, _ = networks.actor.apply(policy_params, carry, obs)
    return carry, mean

  return Policy(lambda: networks_lib.init_carry(networks.config), step)


# (w_actor, w_oracle, w_base) of `mixed_policy` for each policy of the residual env.
MIX_WEIGHTS = {"base": (0.0, 0.0, 0.0), "oracle": (0.0, 1.0, 1.0), "residual": (1.0, 0.0, 0.0),
               "direct": (1.0, 0.0, 1.0)}


def mixed_policy(networks: networks_lib.PPONetworks) -> Policy:
  """Every policy of the residual env in one: τ_r = w_actor π(s) + w_oracle τ* − w_base τ_b.

  The env applies clip(τ_b + τ_r): Base is all weights 0 (τ_r = 0), Oracle (0, 1, 1) (the applied
  torque is τ*, as in the direct-torque env up to float rounding), a residual policy (1, 0, 0)
  and a direct-torque one such as OR (1, 0, 1). The weights and the actor's parameters are the
  evaluator's `params` = (weights (3,), (actor params, normalizer)), so one compiled evaluation
  serves all of them (`train.evaluate.program`).
  """
  actor = actor_policy(networks)

  def step(params, carry, state):
    weights, actor_params = params
    carry, mean = actor.step(actor_params, carry, state)
    mean = jnp.where(weights[0] != 0, mean, 0.0)  # an unused actor cannot bring a NaN in
    return carry, (weights[0] * mean + weights[1] * state.info["oracle_torque"]
                   - weights[2] * state.info["base_torque"])

  return Policy(actor.init, step)


def make_evaluator(env, policy: Policy, num_episodes: int, episode_length: int,
                   record_qpos: bool = False,
                   record: Optional[Callable[[Any, Any], Any]] = None) -> Callable:
  """`(params, key, beta=None) -> Episodes` over `num_episodes` episodes of `env` (a single env).

  `beta`, where given, is passed to `env.reset(key, beta)` as a traced value: the episodes'
  randomization level (`BipedEnv.reset`), so that one program serves a β sweep.
  `record(state, next_state)` (one env's states before and after a step) adds its value at every
  step to `Episodes.trace`.
  """
  n, length = int(num_episodes), int(episode_length)
  if n < 1 or length < 1:
    raise ValueError(f"an evaluation needs at least one episode of one step, got {n} episodes of "
                     f"{length} steps")
  if (most := getattr(env, "max_batch", None)) is not None and n > most:
    raise ValueError(f"an evaluation of {n} episodes runs them in one batch, and this env takes "
                     f"at most {most} (EnvConfig.warp_max_envs)")
  finite = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)

  def run(params, key, beta=None):
    reset = env.reset if beta is None else lambda k: env.reset(k, beta)
    first = jax.vmap(reset)(jax.random.split(key, n))
    carry = jax.vmap(lambda _: policy.init())(jnp.arange(n))
    zero = jnp.zeros((n,))
    sums = jax.tree.map(lambda _: zero, first.metrics)

    def body(c, _):
      s, carry, alive, ret, sums = c
      carry, action = jax.vmap(policy.step, in_axes=(None, 0, 0))(params, carry, s)
      prev, s = s, jax.vmap(env.step)(s, action)
      traced = jax.vmap(record)(prev, s) if record is not None else jnp.zeros(())
      ret = ret + alive * finite(s.reward)
      sums = jax.tree.map(lambda a, m: a + alive * finite(m), sums, s.metrics)
      steps = alive
      qpos = s.data.qpos if record_qpos else jnp.zeros(())
      alive = alive * (1.0 - s.done)
      s = jax.vmap(lambda a, b, keep: wrappers.where_state(keep, a, b))(s, first, alive > 0)
      return (s, carry, alive, ret, sums), (steps, qpos, traced)

    (_, _, alive, ret, sums), (steps, qpos, traced) = jax.lax.scan(
        body, (first, carry, jnp.ones((n,)), zero, sums), None, length=length)
    by_episode = lambda x: jnp.swapaxes(x, 0, 1)
    return Episodes(steps=jnp.sum(steps, axis=0), terminated=1.0 - alive, reward=ret,
                    metrics=sums, qpos=by_episode(qpos) if record_qpos else None,
                    trace=jax.tree.map(by_episode, traced) if record is not None else None)

  return jax.jit(run)


def training_metrics(ep: Episodes) -> Dict[str, jax.Array]:
  """`eval/success` (share of episodes with no termination), `eval/return`, `eval/length`
  (steps survived) and `eval/<metric>` averaged over all the steps the episodes ran."""
  out = {"eval/success": jnp.mean(1.0 - ep.terminated), "eval/return": jnp.mean(ep.reward),
         "eval/length": jnp.mean(ep.steps)}
  total = jnp.maximum(jnp.sum(ep.steps), 1.0)
  out.update({f"eval/{k}": jnp.sum(v) / total for k, v in ep.metrics.items()})
  return out


def paper_metrics(ep: Episodes, dt: float) -> Dict[str, Any]:
  """The paper's metrics: success rate (%), DCM and foot tracking (cm, mean ± std over episodes
  of each episode's mean error), return (the reward of Table III without R_τ, summed over the
  episode) and each episode's survival time (s)."""
  ep = jax.device_get(ep)
  steps = np.asarray(ep.steps)
  per_ep = lambda k: np.asarray(ep.metrics[k]) / np.maximum(steps, 1)
  dcm, foot = 100 * per_ep("dcm_error"), 100 * per_ep("foot_error")
  ret = np.asarray(ep.metrics["return_no_torque"])
  return {
      "success_rate": float(100 * np.mean(1.0 - np.asarray(ep.terminated))),
      "dcm_tracking_cm": [float(dcm.mean()), float(dcm.std())],
      "foot_tracking_cm": [float(foot.mean()), float(foot.std())],
      "return": float(ret.mean()),
      "survived_s": [float(x) for x in steps * dt],
  }
