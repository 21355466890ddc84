"""Westwood Robotics BRUCE: 5-DoF legs and line feet.

Figures from its public model and code. The line foot touches the floor at a
toe and a heel point 8.5 cm apart, 2.5 cm below the ankle axis: it has no CoP authority across the
line, and it cannot resist roll about it (there is no ankle roll joint). Pitch joints turn about -y
so that the published ranges (hip pitch -0.4..2.5, knee -2.5..0.25) read as flexion positive at the
hip and negative at the knee.
"""

from robots._biped import BipedParams, Link
from robots._robot import GaitParams

_TORQUE = 10.5  # Nm: 10.5 Nm peak motors after the 9:1 reduction
_J = dict(armature=0.002, damping=0.05, frictionloss=0.02)

PARAMS = BipedParams(
    name="bruce",
    base_mass=1.436, base_com=(0.0, 0.0, 0.02), base_box=(0.10, 0.15, 0.12),
    torso_pos=(0.0, 0.0, 0.0),
    torso_mass=2 * 0.13,  # the two arms, lumped
    torso_com=(0.0, 0.0, 0.10), torso_box=(0.08, 0.20, 0.16),
    head_radius=0.035,
    legs=(
        Link("hip_yaw", (0.0292, 0.0759, -0.0398), (0, 0, 1), (-0.6, 0.6), _TORQUE, 0.662,
             (0.0, 0.0, -0.01), (0.05, 0.05, 0.05), mirror_range=True, **_J),
        Link("hip_roll", (0.0, 0.0, 0.0), (1, 0, 0), (-0.4, 0.6), _TORQUE, 0.05,
             (0.0, 0.0, 0.0), (0.03, 0.03, 0.03), mirror_range=True, **_J),
        Link("hip_pitch", (0.0, 0.0, 0.0), (0, -1, 0), (-0.4, 2.5), _TORQUE, 0.704,
             (0.0, 0.0, -0.06), (0.04, 0.04, 0.2049), **_J),
        Link("knee", (0.0, 0.0, -0.2049), (0, -1, 0), (-2.5, 0.25), _TORQUE, 0.106,
             (0.0, 0.0, -0.08), (0.02, 0.02, 0.1999), **_J),
        Link("ankle_pitch", (0.0, 0.0, -0.1999), (0, -1, 0), (-1.5, 1.5), _TORQUE, 0.025,
             (0.0075, 0.0, -0.015), (0.085, 0.02, 0.01), **_J),
    ),
    foot_x=(-0.035, 0.05), foot_y=(0.0,), sole_depth=0.025,
    foot_mass_box=(0.085, 0.02, 0.01),
    home_joints={"hip_pitch": 0.6, "knee": -1.2, "ankle_pitch": 0.6},
)

GAIT = GaitParams(step_duration=0.3, double_support_fraction=0.15, stance_width=0.1518,
                  swing_height=0.04, max_command=(0.2, 0.1, 0.4), min_vx=-0.1)
