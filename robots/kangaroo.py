"""PAL Robotics Kangaroo, serial equivalent of its closed-chain legs (femur and knee linkage
collapsed to one knee joint).

Figures from PAL's public serial URDF: offsets, lengths, masses, torques.
The serial URDF sums to about 45 kg without arms; the paper's table says 47 kg, so the torso
carries the difference (arms and electronics lumped in).
"""

from robots._biped import BipedParams, Link
from robots._robot import GaitParams

# femur (3.946) and hip-roll housing (3.658) are one serial link here.
_LEG_MASS = 2.748 + 0.091 + 3.658 + 3.946 + 1.022 + 0.091 + 0.616
_BASE = 2.674 + 3.51  # base and pelvis are rigidly joined
_TOTAL = 47.0

PARAMS = BipedParams(
    name="kangaroo",
    base_mass=_BASE, base_com=(0.0, 0.0, -0.03), base_box=(0.15, 0.25, 0.12),
    torso_pos=(0.0, 0.0, 0.05),
    torso_mass=_TOTAL - _BASE - 2 * _LEG_MASS,  # 13.336 kg torso plus lumped arms
    torso_com=(0.0, 0.0, 0.18), torso_box=(0.20, 0.30, 0.4235),
    head_radius=0.0,
    legs=(
        Link("hip_yaw", (-0.015, 0.08, -0.0585), (0, 0, 1), (-0.5, 0.5), 80.0, 2.748,
             (0.0, 0.0, -0.06), (0.10, 0.10, 0.12), mirror_range=True, armature=0.02),
        Link("hip_pitch", (0.0, 0.0, -0.1175), (0, 1, 0), (-1.8, 0.6), 230.0, 0.091,
             (0.0, 0.0, 0.0), (0.05, 0.05, 0.05), armature=0.04),
        Link("hip_roll", (0.0, 0.0, 0.0), (1, 0, 0), (-0.35, 0.6), 139.0, 3.658 + 3.946,
             (0.0, 0.0, -0.12), (0.10, 0.10, 0.38), mirror_range=True, armature=0.03),
        Link("knee", (0.0, 0.0, -0.380), (0, 1, 0), (0.0, 2.2), 200.0, 1.022,
             (0.0, 0.0, -0.15), (0.06, 0.06, 0.378), armature=0.04),
        Link("ankle_pitch", (0.0, 0.0, -0.378), (0, 1, 0), (-1.0, 0.7), 140.0, 0.091,
             (0.0, 0.0, 0.0), (0.04, 0.04, 0.04), armature=0.02),
        Link("ankle_roll", (0.0, 0.0, 0.0), (1, 0, 0), (-0.4, 0.4), 82.0, 0.616,
             (0.01, 0.0, -0.03), (0.249, 0.10, 0.025), mirror_range=True, armature=0.01),
    ),
    foot_x=(-0.095, 0.115), foot_y=(-0.045, 0.045), sole_depth=0.0425,
    foot_mass_box=(0.249, 0.10, 0.025),
    home_joints={"hip_pitch": -0.5, "knee": 1.0, "ankle_pitch": -0.5},
)

GAIT = GaitParams(step_duration=0.5, double_support_fraction=0.2, stance_width=0.16,
                  swing_height=0.06, max_command=(0.4, 0.2, 0.5), min_vx=-0.2)
