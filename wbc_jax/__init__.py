"""Whole-body control in JAX: dynamics quantities, the fixed-shape QP, and the controller.

    dyn = wbc_jax.from_mjx(model, wbc_jax.forward_mjx(model, data), spec)   # or from_mujoco
    tau, diagnostics = wbc_jax.control(dyn, references, wbc_jax.WBCConfig.for_robot(robot))
"""

# First: imports mujoco.mjx without its notice about the optional warp backend on stdout.
from wbc_jax import mjx_import  # pylint: disable=unused-import
from wbc_jax.controller import Diagnostics
from wbc_jax.controller import TaskReferences
from wbc_jax.controller import WBCConfig
from wbc_jax.controller import control
from wbc_jax.dynamics import Dynamics
from wbc_jax.dynamics import DynamicsSpec
from wbc_jax.dynamics import forward_mujoco
from wbc_jax.dynamics import forward_mjx
from wbc_jax.dynamics import from_mjx
from wbc_jax.dynamics import from_mujoco

__all__ = ["Diagnostics", "Dynamics", "DynamicsSpec", "TaskReferences", "WBCConfig", "control",
           "forward_mjx", "forward_mujoco", "from_mjx", "from_mujoco"]
