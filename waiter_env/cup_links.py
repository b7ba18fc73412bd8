"""The cups as URDF links that hang from the tray by free joints, so that PyBullet integrates them
in tray-relative coordinates.

Each cup is a free body: three prismatic joints along the axes of E and a spherical joint, none
with a limit, a motor, damping or friction, carry it from its Table 2 point. Nothing holds it but
its contact with the tray, where PyBullet's solver applies Coulomb friction (eq. 17) as before.

Why not a loose body in world coordinates: with a 400 us step, a sticking cup then creeps. The
solver holds the contact's relative velocity at zero, but a free body moves on a straight line
within a step while the tray point moves on an arc, and nothing corrects that offset of
a dt^2 / 2 per step. On the paper's plan (joint 1 at 3.9 rad/s, the tray 1.5-1.9 m out) it added
up to 1.5-1.8 mm per cup; a joint chain from the tray keeps the cup's offset in E as the
integrated state, so a sticking cup stays put (0.02-0.07 mm on the same plan) and sliding, tipping
or falling off the tray still happen as they would.
"""
from __future__ import annotations

import numpy as np

from .scenario import CupSpec

SLIDE_AXES = ("x", "y", "z")
CUP_RGBA = "0.9 0.9 0.92 1"
# the joints' intermediate links: light enough to leave the cup's dynamics alone (7 orders of
# magnitude below its mass), heavy enough for the articulated-body recursion
MASSLESS_KG = 1e-6


def cup_link_name(index: int) -> str:
    return f"cup{index}"


def slide_joint_name(index: int, axis: str) -> str:
    return f"cup{index}_{axis}"


def with_cups(robot_urdf: str, cups: CupSpec, foot_radius_m: float, parent: str = "tray") -> str:
    """The robot's URDF text with each cup of ``cups`` appended under the link ``parent``."""
    if "</robot>" not in robot_urdf:
        raise ValueError("the robot URDF has no closing </robot> tag")
    chains = "\n".join(_cup_chain(i, pos, cups, foot_radius_m, parent)
                       for i, pos in enumerate(np.asarray(cups.positions_m, float)))
    return robot_urdf.replace("</robot>", chains + "\n</robot>")


def _cup_chain(index: int, pos_E, cups: CupSpec, foot_radius_m: float, parent: str) -> str:
    parts = []
    for k, axis in enumerate(SLIDE_AXES):
        child = slide_joint_name(index, axis)
        origin = _xyz(pos_E) if k == 0 else "0 0 0"
        direction = " ".join("1" if a == axis else "0" for a in SLIDE_AXES)
        parts.append(_massless_link(child))
        # lower > upper: PyBullet then enforces no limit
        parts.append(f'<joint name="{child}" type="prismatic"><parent link="{parent}"/><child link="{child}"/>'
                     f'<origin xyz="{origin}"/><axis xyz="{direction}"/>'
                     f'<limit lower="1" upper="-1" effort="0" velocity="1000"/></joint>')
        parent = child
    parts.append(_cup_link(index, cups, foot_radius_m))
    parts.append(f'<joint name="{cup_link_name(index)}_rotation" type="spherical"><parent link="{parent}"/>'
                 f'<child link="{cup_link_name(index)}"/><axis xyz="0 0 1"/></joint>')
    return "\n".join(parts)


def _cup_link(index: int, cups: CupSpec, foot_radius_m: float) -> str:
    """A uniform solid cylinder standing on a foot ring of three small spheres on its rim. Three
    point contacts carry the same Coulomb cone as a flat base (the slip condition of eq. 17 does
    not depend on the contact area) at three quarters of the solver cost of a cylinder's four."""
    r, h, m = cups.radius_m, cups.height_m, cups.mass_kg
    i_xx, i_zz = m * (3 * r**2 + h**2) / 12.0, m * r**2 / 2.0
    feet = "".join(
        f'<collision><origin xyz="{_xyz([(r - foot_radius_m) * np.cos(a), (r - foot_radius_m) * np.sin(a), -h / 2 + foot_radius_m])}"/>'
        f'<geometry><sphere radius="{foot_radius_m!r}"/></geometry></collision>'
        for a in 2.0 * np.pi * np.arange(3) / 3.0)
    return (f'<link name="{cup_link_name(index)}"><inertial><mass value="{m!r}"/>'
            f'<inertia ixx="{i_xx!r}" iyy="{i_xx!r}" izz="{i_zz!r}" ixy="0" ixz="0" iyz="0"/></inertial>'
            f'<visual><geometry><cylinder radius="{r!r}" length="{h!r}"/></geometry>'
            f'<material name="{cup_link_name(index)}"><color rgba="{CUP_RGBA}"/></material></visual>{feet}</link>')


def _massless_link(name: str) -> str:
    i = MASSLESS_KG * 1e-4
    return (f'<link name="{name}"><inertial><mass value="{MASSLESS_KG!r}"/>'
            f'<inertia ixx="{i!r}" iyy="{i!r}" izz="{i!r}" ixy="0" ixz="0" iyz="0"/></inertial></link>')


def _xyz(v) -> str:
    return " ".join(repr(float(x)) for x in v)
