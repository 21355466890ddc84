"""Unitree H1-2, serial-chain legs, arms lumped into the torso.

Figures from Unitree's public h1_2 description: leg offsets, link lengths,
link masses, joint ranges and torque limits. Total 67.4 kg with the arms; the torso carries
what the legs and pelvis do not.
"""

from robots._biped import BipedParams, Link
from robots._robot import GaitParams

_LEG_MASS = 2.829 + 2.920 + 4.962 + 3.839 + 0.102 + 0.747
_PELVIS = 5.983
_TOTAL = 67.4

PARAMS = BipedParams(
    name="h1_2",
    base_mass=_PELVIS, base_com=(0.0, 0.0, -0.05), base_box=(0.15, 0.30, 0.15),
    torso_pos=(0.0, 0.0, 0.05),
    torso_mass=_TOTAL - _PELVIS - 2 * _LEG_MASS,  # torso, arms and hands
    torso_com=(0.0, 0.0, 0.20), torso_box=(0.22, 0.40, 0.50),
    head_radius=0.10,
    legs=(
        Link("hip_yaw", (0.0, 0.0875, -0.1632), (0, 0, 1), (-0.43, 0.43), 200.0, 2.829,
             (0.0, 0.03, 0.0), (0.10, 0.10, 0.10), mirror_range=True, armature=6e-4 * 36),
        Link("hip_pitch", (0.0, 0.0755, 0.0), (0, 1, 0), (-3.14, 2.5), 200.0, 2.920,
             (0.0, 0.0, 0.0), (0.10, 0.10, 0.10), armature=6e-4 * 36),
        Link("hip_roll", (0.0, 0.0, 0.0), (1, 0, 0), (-0.43, 3.14), 200.0, 4.962,
             (0.0, 0.0, -0.12), (0.10, 0.10, 0.40), mirror_range=True, armature=6e-4 * 36),
        Link("knee", (0.0, 0.0, -0.40), (0, 1, 0), (-0.12, 2.19), 300.0, 3.839,
             (0.0, 0.0, -0.14), (0.08, 0.08, 0.40), armature=6e-4 * 64),
        Link("ankle_pitch", (0.0, 0.0, -0.40), (0, 1, 0), (-0.897, 0.524), 60.0, 0.102,
             (0.0, 0.0, 0.0), (0.04, 0.04, 0.04), armature=6e-4 * 16),
        Link("ankle_roll", (0.0, 0.0, -0.02), (1, 0, 0), (-0.262, 0.262), 40.0, 0.747,
             (0.044, 0.0, -0.03), (0.26, 0.086, 0.05), mirror_range=True, armature=6e-4 * 16),
    ),
    foot_x=(-0.086, 0.174), foot_y=(-0.043, 0.043), sole_depth=0.045,
    foot_mass_box=(0.26, 0.086, 0.03),
    home_joints={"hip_pitch": -0.6, "knee": 1.2, "ankle_pitch": -0.6},
)

GAIT = GaitParams(step_duration=0.6, double_support_fraction=0.2, stance_width=0.326,
                  swing_height=0.08, max_command=(0.4, 0.2, 0.5), min_vx=-0.2)
