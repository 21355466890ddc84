"""Whole-body control in JAX: dynamics quantities (and, on top of them, the QP controller)."""

from wbc_jax.dynamics import Dynamics
from wbc_jax.dynamics import DynamicsSpec
from wbc_jax.dynamics import forward_mujoco
from wbc_jax.dynamics import forward_mjx
from wbc_jax.dynamics import from_mjx
from wbc_jax.dynamics import from_mujoco

__all__ = ["Dynamics", "DynamicsSpec", "forward_mjx", "forward_mujoco", "from_mjx",
           "from_mujoco"]
