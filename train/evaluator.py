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
  """
  steps: jax.Array
  terminated: jax.Array
  reward: jax.Array
  metrics: Dict[str, jax.Array]
  qpos: Optional[jax.Array] = None


def actor_policy(networks: networks_lib.PPONetworks) -> Policy:
  """The deterministic (mean) action of the actor; params = (policy params, normalizer)."""
  clip = networks.config.obs_clip

  def step(params, carry, state):
    policy_params, normalizer = params
    obs = networks_lib.normalize(normalizer["state"], state.obs["state"], clip)
    carry, mean, _ = networks.actor.apply(policy_params, carry, obs)
    return carry, mean

  return Policy(lambda: networks_lib.init_carry(networks.config), step)


def make_evaluator(env, policy: Policy, num_episodes: int, episode_length: int,
                   record_qpos: bool = False) -> Callable:
  """`(params, key) -> Episodes` over `num_episodes` episodes of `env` (a single env)."""
  n, length = int(num_episodes), int(episode_length)
  if n < 1 or length < 1:
    raise ValueError(f"an evaluation needs at least one episode of one step, got {n} episodes of "
                     f"{length} steps")
  finite = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)

  def run(params, key):
    first = jax.vmap(env.reset)(jax.random.split(key, n))
    carry = jax.vmap(lambda _: policy.init())(jnp.arange(n))
    zero = jnp.zeros((n,))
    sums = jax.tree.map(lambda _: zero, first.metrics)

    def body(c, _):
      s, carry, alive, ret, sums = c
      carry, action = jax.vmap(policy.step, in_axes=(None, 0, 0))(params, carry, s)
      s = jax.vmap(env.step)(s, action)
      ret = ret + alive * finite(s.reward)
      sums = jax.tree.map(lambda a, m: a + alive * finite(m), sums, s.metrics)
      steps = alive
      qpos = s.data.qpos if record_qpos else jnp.zeros(())
      alive = alive * (1.0 - s.done)
      s = jax.tree.map(lambda a, b: jnp.where(
          jnp.reshape(alive > 0, alive.shape + (1,) * (a.ndim - 1)), a, b), s, first)
      return (s, carry, alive, ret, sums), (steps, qpos)

    (_, _, alive, ret, sums), (steps, qpos) = jax.lax.scan(
        body, (first, carry, jnp.ones((n,)), zero, sums), None, length=length)
    return Episodes(steps=jnp.sum(steps, axis=0), terminated=1.0 - alive, reward=ret,
                    metrics=sums, qpos=jnp.swapaxes(qpos, 0, 1) if record_qpos else None)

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
