"""Write the shipped dual-arm robot, ``mgwarp/assets/dual_arm.urdf``.

Two 7-DoF arms (shoulder pitch/roll/yaw, elbow, wrist yaw/pitch/roll) on a fixed torso, with human-like link
lengths (upper arm 0.30 m, forearm 0.28 m) and capsule/box/sphere collision geometry on every link (a capsule
as a cylinder plus two spheres: URDF has no capsule). Z is up, X points forward (towards the table), Y to the
robot's left. At q = 0 the arms hang straight down.

Usage: ``python tools/make_dual_arm.py [--out PATH]``. The file is generated so that the numbers live in one
readable place; the URDF is then the robot's only kinematic description.
"""

from __future__ import annotations

import argparse
from pathlib import Path

TORSO_SIZE = (0.18, 0.30, 0.45)  # box [m], centred at TORSO_CENTER
TORSO_CENTER = (0.0, 0.0, 0.90)
SHOULDER_Y = 0.23  # |y| of the shoulder joints [m]
SHOULDER_Z = 1.10  # z of the shoulder joints [m]
UPPER_ARM = 0.30  # shoulder -> elbow [m]
FOREARM = 0.28  # elbow -> wrist [m]
HAND = 0.10  # palm length [m]
UPPER_ARM_SPLIT = 0.12  # shoulder -> shoulder-yaw joint [m]
FOREARM_SPLIT = 0.14  # elbow -> wrist-yaw joint [m]

# joint name suffix, axis (in the parent-aligned joint frame), limits [rad] for the left arm; the right arm
# mirrors roll and yaw.
ARM_JOINTS = [
    ("shoulder_pitch", (0, 1, 0), (-3.0, 1.0)),
    ("shoulder_roll", (1, 0, 0), (-0.9, 2.0)),
    ("shoulder_yaw", (0, 0, 1), (-2.0, 2.0)),
    ("elbow", (0, 1, 0), (-2.4, 0.0)),
    ("wrist_yaw", (0, 0, 1), (-2.0, 2.0)),
    ("wrist_pitch", (0, 1, 0), (-1.2, 1.2)),
    ("wrist_roll", (1, 0, 0), (-1.0, 1.0)),
]


def _inertial(mass: float, ixx: float, iyy: float, izz: float, xyz=(0.0, 0.0, 0.0)) -> str:
    x, y, z = xyz
    return (
        f'    <inertial><origin xyz="{x:g} {y:g} {z:g}"/><mass value="{mass:g}"/>'
        f'<inertia ixx="{ixx:g}" ixy="0" ixz="0" iyy="{iyy:g}" iyz="0" izz="{izz:g}"/></inertial>\n'
    )


def _capsule_link(name: str, radius: float, length: float, mass: float) -> str:
    """A link whose capsule runs from its origin down to z = -length.

    URDF has no capsule: it is written the URDF way, a cylinder and a sphere of its radius on each end cap, which
    ``Robot.from_file`` loads back as one capsule (``mgwarp.urdf.fuse_urdf_capsules``).
    """
    cyl = length - 2.0 * radius
    i_long = 0.5 * mass * radius**2
    i_tr = mass * (3 * radius**2 + length**2) / 12.0
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, i_tr, i_tr, i_long, (0, 0, -length / 2))
        + f'    <collision><origin xyz="0 0 {-length / 2:g}"/>'
        f'<geometry><cylinder radius="{radius:g}" length="{cyl:g}"/></geometry></collision>\n'
        + "".join(
            f'    <collision><origin xyz="0 0 {z:g}"/><geometry><sphere radius="{radius:g}"/></geometry></collision>\n'
            for z in (-length / 2 + cyl / 2, -length / 2 - cyl / 2)
        )
        + "  </link>\n"
    )


def _sphere_link(name: str, radius: float, mass: float) -> str:
    i = 0.4 * mass * radius**2
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, i, i, i)
        + f'    <collision><geometry><sphere radius="{radius:g}"/></geometry></collision>\n'
        f"  </link>\n"
    )


def _box_link(name: str, size: tuple[float, float, float], center: tuple[float, float, float], mass: float) -> str:
    sx, sy, sz = size
    cx, cy, cz = center
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, mass * (sy**2 + sz**2) / 12, mass * (sx**2 + sz**2) / 12, mass * (sx**2 + sy**2) / 12, center)
        + f'    <collision><origin xyz="{cx:g} {cy:g} {cz:g}"/>'
        f'<geometry><box size="{sx:g} {sy:g} {sz:g}"/></geometry></collision>\n'
        f"  </link>\n"
    )


def _joint(name: str, parent: str, child: str, xyz, axis, limits) -> str:
    x, y, z = xyz
    ax, ay, az = axis
    lo, hi = limits
    return (
        f'  <joint name="{name}" type="revolute">\n'
        f'    <parent link="{parent}"/><child link="{child}"/>\n'
        f'    <origin xyz="{x:g} {y:g} {z:g}" rpy="0 0 0"/><axis xyz="{ax:g} {ay:g} {az:g}"/>\n'
        f'    <limit lower="{lo:g}" upper="{hi:g}" effort="80" velocity="3.0"/>\n'
        f"  </joint>\n"
    )


def _cylinder_link(name: str, radius: float, top: float, bottom: float, mass: float) -> str:
    """A link whose cylinder spans z in [-bottom, -top] below its origin."""
    length = bottom - top
    i_tr = mass * (3 * radius**2 + length**2) / 12.0
    zc = -(top + bottom) / 2
    return (
        f'  <link name="{name}">\n'
        + _inertial(mass, i_tr, i_tr, 0.5 * mass * radius**2, (0, 0, zc))
        + f'    <collision><origin xyz="0 0 {zc:g}"/>'
        f'<geometry><cylinder radius="{radius:g}" length="{length:g}"/></geometry></collision>\n'
        f"  </link>\n"
    )


def _arm(side: str) -> str:
    """One arm. The shoulder-yaw and wrist-yaw joints split the upper arm and the forearm along their axes."""
    sign = 1.0 if side == "left" else -1.0
    links = [
        (_sphere_link(f"{side}_shoulder", 0.06, 1.5), (0.0, sign * SHOULDER_Y, SHOULDER_Z)),
        (_cylinder_link(f"{side}_upper_arm_top", 0.05, 0.065, UPPER_ARM_SPLIT, 0.8), (0.0, 0.0, 0.0)),
        (_capsule_link(f"{side}_upper_arm", 0.045, UPPER_ARM - UPPER_ARM_SPLIT, 1.5), (0.0, 0.0, -UPPER_ARM_SPLIT)),
        (_capsule_link(f"{side}_forearm", 0.04, FOREARM_SPLIT, 0.8), (0.0, 0.0, -(UPPER_ARM - UPPER_ARM_SPLIT))),
        (_capsule_link(f"{side}_wrist", 0.035, FOREARM - FOREARM_SPLIT - 0.04, 0.4), (0.0, 0.0, -FOREARM_SPLIT)),
        (_sphere_link(f"{side}_wrist_pitch_link", 0.03, 0.2), (0.0, 0.0, -(FOREARM - FOREARM_SPLIT))),
        (_box_link(f"{side}_hand", (0.05, 0.09, HAND), (0.0, 0.0, -HAND / 2 - 0.02), 0.5), (0.0, 0.0, 0.0)),
    ]
    out = "".join(text for text, _ in links)
    parent = "torso"
    for (suffix, axis, (lo, hi)), (text, xyz) in zip(ARM_JOINTS, links, strict=True):
        child = text.split('"')[1]
        if side == "right" and suffix in ("shoulder_roll", "shoulder_yaw", "wrist_yaw", "wrist_roll"):
            lo, hi = -hi, -lo
        out += _joint(f"{side}_{suffix}", parent, child, xyz, axis, (lo, hi))
        parent = child
    return out


def make_urdf() -> str:
    """The dual-arm robot as URDF text."""
    body = _box_link("torso", TORSO_SIZE, TORSO_CENTER, 20.0)
    body += _sphere_link("head", 0.09, 3.0)
    body += (
        '  <joint name="neck" type="fixed"><parent link="torso"/><child link="head"/>'
        f'<origin xyz="0 0 {TORSO_CENTER[2] + TORSO_SIZE[2] / 2 + 0.11:g}"/></joint>\n'
    )
    body += _arm("left") + _arm("right")
    return f'<?xml version="1.0"?>\n<robot name="mgwarp_dual_arm">\n{body}</robot>\n'


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(__file__).resolve().parents[1] / "mgwarp" / "assets" / "dual_arm.urdf"
    parser.add_argument("--out", type=Path, default=default, help=f"output URDF (default: {default})")
    args = parser.parse_args()
    args.out.write_text(make_urdf())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
