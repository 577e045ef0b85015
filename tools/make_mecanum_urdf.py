"""Generate urdf/mecanum.urdf: a 3 kg Mecanum base with 12 passive capsule rollers per wheel and a 2D LiDAR.

Run `python tools/make_mecanum_urdf.py` after changing a dimension here; the test suite checks that
the committed file equals this script's output, so the two never drift apart.

URDF 1.0 has no capsule, so each roller's collision is written as its exact decomposition: a
cylinder along the roller axis plus a sphere at each end (urdfdom and yourdfpy read that);
sim/ fuses the three back into one native capsule when it loads the robot into PyBullet.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

OUT = Path(__file__).resolve().parent.parent / "urdf" / "mecanum.urdf"

# name: (x, y of the hub, sign of the ground-contact roller axis' y component)
# FL/RR rollers touch the ground along (1, -1), FR/RL along (1, 1); with the hub axes along +y
# this gives the DESIGN.md inverse kinematics w_FL = (vx - vy - k w) / r etc.
WHEELS = {
    "fl": (0.1, 0.1, -1.0),
    "fr": (0.1, -0.1, 1.0),
    "rl": (-0.1, 0.1, 1.0),
    "rr": (-0.1, -0.1, -1.0),
}


@dataclass(frozen=True)
class Dimensions:
    """Every length (m), mass (kg) and limit of the robot; the roller shape is chosen for a round hull."""

    total_mass: float = 3.0
    rollers: int = 12
    roller_radius: float = 0.012
    roller_centre_radius: float = 0.028  # hub axis to roller axis
    # Half-angle, seen from the hub axis, that the roller's centre segment spans (deg). 7.5 deg (a
    # quarter of the 30 deg pitch) minimises the hull's out-of-roundness to 0.86 % of the centre
    # radius: tan(beta) = a / R_c with a the segment's tangential half-extent.
    roller_span_deg: float = 7.5
    roller_density: float = 1100.0  # polyurethane over nylon
    hub_radius: float = 0.018
    hub_width: float = 0.03
    hub_mass: float = 0.08
    chassis: tuple[float, float, float] = (0.26, 0.16, 0.06)  # visual body, centred 0.01 above the axles
    chassis_z: float = 0.01
    # Collision box of the base: the footprint over the wheels (bumper), clear of the ground.
    footprint: tuple[float, float] = (0.29, 0.24)
    footprint_bottom: float = -0.025  # below the axle plane; the axles are 0.040 above the ground
    footprint_top: float = 0.045
    lidar_radius: float = 0.035
    lidar_height: float = 0.04
    lidar_mass: float = 0.17  # an RPLIDAR A1
    # Scan plane above the base_link origin (the axle plane): 0.2 m above the ground on a mast,
    # clear of the bounding boxes of every robot's rollers and body, which ray casts would
    # otherwise test shape by shape (13 ms instead of 2 ms per 10-robot scan, docs/sim.md).
    lidar_scan_z: float = 0.16
    mast_radius: float = 0.008
    lidar_scan_below_top: float = 0.01  # scan plane below the housing's top
    wheel_effort: float = 0.4  # N m, a 12 V geared DC motor's rated torque
    wheel_velocity: float = 34.5  # rad/s, its no-load speed (330 rpm)

    @property
    def roller_segment(self) -> float:
        """Length of the capsule's centre segment: 2 sqrt(2) R_c tan(beta), the segment at 45 degrees."""
        return 2.0 * math.sqrt(2.0) * self.roller_centre_radius * math.tan(math.radians(self.roller_span_deg))


def _f(x: float) -> str:
    """A fixed, platform-independent number format, so regeneration is byte-identical."""
    s = f"{x:.9f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _inertia(ixx: float, iyy: float, izz: float) -> str:
    return f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>'


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (m * (sy * sy + sz * sz) / 12, m * (sx * sx + sz * sz) / 12, m * (sx * sx + sy * sy) / 12)


def _cylinder_inertia(m: float, r: float, length: float) -> tuple[float, float, float]:
    """Solid cylinder about its centre, axis along z."""
    side = m * (3 * r * r + length * length) / 12
    return (side, side, m * r * r / 2)


def capsule_mass_inertia(density: float, r: float, length: float) -> tuple[float, tuple[float, float, float]]:
    """Mass and principal inertia (axis along z) of a solid capsule with centre segment `length`."""
    m_cyl = density * math.pi * r * r * length
    m_caps = density * 4.0 / 3.0 * math.pi * r**3
    izz = m_cyl * r * r / 2 + m_caps * 2 * r * r / 5
    ixx = m_cyl * (length * length / 12 + r * r / 4) + m_caps * (
        2 * r * r / 5 + length * length / 4 + 3 * length * r / 8
    )
    return m_cyl + m_caps, (ixx, ixx, izz)


def _roller_pose(d: Dimensions, k: int, sign: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Centre and rpy of roller k in its hub frame: rotated by 2 pi k / n about the hub axis (y)."""
    a = 2.0 * math.pi * k / d.rollers
    centre = (-d.roller_centre_radius * math.sin(a), 0.0, -d.roller_centre_radius * math.cos(a))
    # At the bottom (a = 0) the roller axis is (1, sign, 0) / sqrt 2; rotating by a about y gives:
    axis = (math.cos(a) / math.sqrt(2.0), sign / math.sqrt(2.0), -math.sin(a) / math.sqrt(2.0))
    yaw = math.atan2(axis[1], axis[0])
    pitch = math.acos(max(-1.0, min(1.0, axis[2])))
    return centre, (0.0, pitch, yaw)


def generate(d: Dimensions = Dimensions()) -> str:
    """The URDF text."""
    seg = d.roller_segment
    m_roller, i_roller = capsule_mass_inertia(d.roller_density, d.roller_radius, seg)
    hub_i = _cylinder_inertia(d.hub_mass, d.hub_radius, d.hub_width)
    wheel_mass = d.hub_mass + d.rollers * m_roller
    lidar_i = _cylinder_inertia(d.lidar_mass, d.lidar_radius, d.lidar_height)
    base_mass = d.total_mass - 4 * wheel_mass - d.lidar_mass
    if base_mass <= 0:
        raise ValueError(f"total_mass {d.total_mass} kg leaves no mass for the base (wheels {4 * wheel_mass:.3f} kg)")
    base_i = _box_inertia(base_mass, *d.chassis)
    mast_top = d.lidar_scan_z + d.lidar_scan_below_top - d.lidar_height
    mast_len = mast_top - d.footprint_top
    fp_h = d.footprint_top - d.footprint_bottom
    fp_z = (d.footprint_top + d.footprint_bottom) / 2
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by tools/make_mecanum_urdf.py; do not edit by hand. -->",
        '<robot name="mecanum">',
        '  <material name="chassis"><color rgba="0.2 0.25 0.3 1"/></material>',
        '  <material name="hub"><color rgba="0.7 0.7 0.72 1"/></material>',
        '  <material name="roller"><color rgba="0.1 0.1 0.1 1"/></material>',
        '  <material name="lidar"><color rgba="0.05 0.05 0.05 1"/></material>',
        '  <link name="base_link">',
        "    <inertial>",
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <mass value="{_f(base_mass)}"/>',
        f"      {_inertia(*base_i)}",
        "    </inertial>",
        "    <visual>",
        f'      <origin xyz="{_v(0, 0, d.chassis_z)}" rpy="0 0 0"/>',
        f'      <geometry><box size="{_v(*d.chassis)}"/></geometry>',
        '      <material name="chassis"/>',
        "    </visual>",
        "    <visual>",
        f'      <origin xyz="{_v(0, 0, (d.footprint_top + mast_top) / 2)}" rpy="0 0 0"/>',
        f'      <geometry><cylinder radius="{_f(d.mast_radius)}" length="{_f(mast_len)}"/></geometry>',
        '      <material name="hub"/>',
        "    </visual>",
        '    <collision name="footprint">',
        f'      <origin xyz="{_v(0, 0, fp_z)}" rpy="0 0 0"/>',
        f'      <geometry><box size="{_v(d.footprint[0], d.footprint[1], fp_h)}"/></geometry>',
        "    </collision>",
        "  </link>",
    ]
    for name, (x, y, sign) in WHEELS.items():
        hub = f"wheel_{name}_link"
        lines += [
            f'  <link name="{hub}">',
            "    <inertial>",
            '      <origin xyz="0 0 0" rpy="0 0 0"/>',
            f'      <mass value="{_f(d.hub_mass)}"/>',
            f"      {_inertia(hub_i[0], hub_i[2], hub_i[1])}",
            "    </inertial>",
            "    <visual>",
            f'      <origin xyz="0 0 0" rpy="{_v(math.pi / 2, 0, 0)}"/>',
            f'      <geometry><cylinder radius="{_f(d.hub_radius)}" length="{_f(d.hub_width)}"/></geometry>',
            '      <material name="hub"/>',
            "    </visual>",
            "  </link>",
            f'  <joint name="wheel_{name}_joint" type="continuous">',
            '    <parent link="base_link"/>',
            f'    <child link="{hub}"/>',
            f'    <origin xyz="{_v(x, y, 0)}" rpy="0 0 0"/>',
            '    <axis xyz="0 1 0"/>',
            f'    <limit effort="{_f(d.wheel_effort)}" velocity="{_f(d.wheel_velocity)}"/>',
            '    <dynamics damping="0" friction="0"/>',
            "  </joint>",
        ]
        for k in range(d.rollers):
            roller = f"roller_{name}_{k:02d}_link"
            centre, rpy = _roller_pose(d, k, sign)
            lines += [
                f'  <link name="{roller}">',
                "    <inertial>",
                '      <origin xyz="0 0 0" rpy="0 0 0"/>',
                f'      <mass value="{_f(m_roller)}"/>',
                f"      {_inertia(*i_roller)}",
                "    </inertial>",
                "    <visual>",
                '      <origin xyz="0 0 0" rpy="0 0 0"/>',
                f'      <geometry><cylinder radius="{_f(d.roller_radius)}" length="{_f(seg)}"/></geometry>',
                '      <material name="roller"/>',
                "    </visual>",
                '    <collision name="capsule_body">',
                '      <origin xyz="0 0 0" rpy="0 0 0"/>',
                f'      <geometry><cylinder radius="{_f(d.roller_radius)}" length="{_f(seg)}"/></geometry>',
                "    </collision>",
                '    <collision name="capsule_cap_top">',
                f'      <origin xyz="{_v(0, 0, seg / 2)}" rpy="0 0 0"/>',
                f'      <geometry><sphere radius="{_f(d.roller_radius)}"/></geometry>',
                "    </collision>",
                '    <collision name="capsule_cap_bottom">',
                f'      <origin xyz="{_v(0, 0, -seg / 2)}" rpy="0 0 0"/>',
                f'      <geometry><sphere radius="{_f(d.roller_radius)}"/></geometry>',
                "    </collision>",
                "  </link>",
                f'  <joint name="roller_{name}_{k:02d}_joint" type="continuous">',
                f'    <parent link="{hub}"/>',
                f'    <child link="{roller}"/>',
                f'    <origin xyz="{_v(*centre)}" rpy="{_v(*rpy)}"/>',
                '    <axis xyz="0 0 1"/>',
                '    <dynamics damping="0" friction="0"/>',
                "  </joint>",
            ]
    housing_centre = d.lidar_scan_below_top - d.lidar_height / 2  # the frame is the scan centre, not the COM
    lines += [
        '  <link name="lidar_link">',
        "    <inertial>",
        f'      <origin xyz="{_v(0, 0, housing_centre)}" rpy="0 0 0"/>',
        f'      <mass value="{_f(d.lidar_mass)}"/>',
        f"      {_inertia(*lidar_i)}",
        "    </inertial>",
        "    <visual>",
        f'      <origin xyz="{_v(0, 0, housing_centre)}" rpy="0 0 0"/>',
        f'      <geometry><cylinder radius="{_f(d.lidar_radius)}" length="{_f(d.lidar_height)}"/></geometry>',
        '      <material name="lidar"/>',
        "    </visual>",
        # A sphere centred in the scan plane cuts that plane in the housing's own circle, so other
        # robots' beams read the same ranges; Bullet casts rays against it 4x faster than against
        # a cylinder (docs/sim.md). Contacts between robots go through the footprint box.
        '    <collision name="scan_section">',
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <geometry><sphere radius="{_f(d.lidar_radius)}"/></geometry>',
        "    </collision>",
        "  </link>",
        '  <joint name="lidar_joint" type="fixed">',
        '    <parent link="base_link"/>',
        '    <child link="lidar_link"/>',
        f'    <origin xyz="{_v(0, 0, d.lidar_scan_z)}" rpy="0 0 0"/>',
        "  </joint>",
        "</robot>",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=OUT, help=f"where to write (default {OUT})")
    args = p.parse_args(argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(generate())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
