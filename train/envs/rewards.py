"""Rewards of the paper's Table III and its termination rule."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class RewardConfig:
  """Table III: each term is w · exp(−λ d), given as (w, λ)."""

  dcm: tuple = (20.0, 10.0)  # d = ‖e_ξ‖ (m)
  foot: tuple = (5.0, 10.0)  # d = ‖e_foot‖ (m), both feet
  torso_rot: tuple = (1.0, 10.0)  # d = ‖e_rot‖ (rad)
  torque: tuple = (5.0, 0.01)  # d = ‖τ − τ*‖ (Nm)
  smooth: tuple = (0.01, 0.01)  # d = ‖τ_t − τ_t−1‖ (Nm)
  termination: float = -20.0
  use_torque_reward: bool = True

  def __post_init__(self):
    for f in dataclasses.fields(self):
      value = getattr(self, f.name)
      if isinstance(value, tuple) and len(value) != 2:
        raise ValueError(f"RewardConfig.{f.name} must be a (weight, lambda) pair, got {value!r}")


TERMS = ("dcm", "foot", "torso_rot", "torque", "smooth", "termination")


def _reward(w_lambda, d):
  w, lam = w_lambda
  return w * jnp.exp(-lam * d)


def reward_terms(cfg: RewardConfig, e_dcm, e_foot, e_rot, tau, tau_star, tau_prev, terminated):
  """Table III, each term w·exp(−λ d). Returns a dict of () floats keyed by `TERMS`."""
  terms = {
      "dcm": _reward(cfg.dcm, jnp.linalg.norm(e_dcm)),
      "foot": _reward(cfg.foot, jnp.linalg.norm(e_foot)),
      "torso_rot": _reward(cfg.torso_rot, jnp.linalg.norm(e_rot)),
      "torque": _reward(cfg.torque, jnp.linalg.norm(tau - tau_star)),
      "smooth": _reward(cfg.smooth, jnp.linalg.norm(tau - tau_prev)),
      "termination": cfg.termination * terminated,
  }
  if not cfg.use_torque_reward:
    terms["torque"] = jnp.zeros_like(terms["torque"])
  return terms


def termination(dcm_limit: float, e_dcm, base_height, finite, fall_height):
  """1.0 when ‖e_ξ‖ > `dcm_limit` (the paper's rule, 0.2 m), on a fall (base below
  `fall_height`) or a non-finite state."""
  bad = (~finite) | (base_height < fall_height) | (jnp.linalg.norm(e_dcm) > dcm_limit)
  return jnp.where(jnp.isfinite(jnp.linalg.norm(e_dcm)), bad, True).astype(jnp.float32)
