"""The MJCF scene writer: MuJoCo text for curated objects and the bench's grippers.

The same functions write the scene the MuJoCo engine (``curate.sim.engines.mujoco``) compiles
and the files of ``curate export mjcf`` (``curate.export.mjcf``), so what users load is what
the bench simulates.

Conventions (docs/sim2sim.md):

- An object is one body whose frame is the manifest's object frame (the URDF link frame): its
  meshes, point cloud and resting pose are in that frame. Its ``<inertial>`` carries the
  manifest's ``mass_kg``, ``com`` and full ``inertia`` (``fullinertia``); geoms add no mass.
- Collision: one mesh geom per verified hull of the manifest (group 3, ``priority`` 1 so that
  the object's friction is the contact's, as PyBullet's product rule gives with a partner of
  friction 1). The visual mesh is a geom in group 1 that collides with nothing.
- Friction maps from PyBullet's combination rules (bullet3 ``btManifoldResult``):
  sliding ``mu_a * mu_b``; rolling ``r_a * mu_b + r_b * mu_a``; spinning likewise. See
  :func:`combined_friction`.
- Grippers: the URDF's links, geometry and joint limits, with a MuJoCo ``position`` actuator
  per drive joint whose ``forcerange`` is the drive force. PyBullet's speed cap on the drives
  (``GripperSpec.pin_velocity_mps``) is not part of the MJCF: the env ramps the actuator's
  setpoint at that speed (curate.sim.engines.mujoco).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.sim.gripper import GripperSpec, _box_inertia, _f, _v, pin_layout

OBJECT_GROUP = 3
"""Geom group of the object's collision hulls; the env's rays see only this group."""
GRIPPER_GROUP = 0
"""Geom group of the gripper's collision geoms."""
VISUAL_GROUP = 1
"""Geom group of visual-only geoms."""
# Gripper geoms carry contype 2 / conaffinity 1 and objects contype 1 / conaffinity 3: a gripper
# touches objects and default-bit geoms (a user's floor) but never itself, as PyBullet loads the
# URDF without self-collision (the opposing pin tips meet at full travel).
GRIPPER_CONTACT = f'group="{GRIPPER_GROUP}" contype="2" conaffinity="1"'


@dataclass(frozen=True)
class ContactSettings:
    """How an object's hulls make contact (the MuJoCo side of the friction mapping)."""

    sliding: float = 0.2
    """Sliding friction of the object's contacts (PyBullet: object x partner lateral)."""
    torsional: float = 0.0
    """Torsional friction, m (PyBullet's spinning friction combined; the bench's is 0)."""
    rolling: float = 0.001
    """Rolling friction, m (PyBullet: r_obj * mu_partner + r_partner * mu_obj)."""
    condim: int = 3
    """Contact dimensionality: 3 sliding only, 4 adds torsional, 6 adds rolling."""


def combined_friction(
    lateral_a: float, lateral_b: float, rolling_a: float = 0.0, rolling_b: float = 0.0,
    spinning_a: float = 0.0, spinning_b: float = 0.0,
) -> tuple[float, float, float]:
    """PyBullet's (Bullet 2.87+) combined coefficients of one contact between bodies a and b.

    Returns: (sliding, torsional, rolling): ``mu_a mu_b``, ``s_a mu_b + s_b mu_a``,
    ``r_a mu_b + r_b mu_a``, each clamped to [-10, 10] as Bullet does.
    """
    def clamp(x: float) -> float:
        return max(-10.0, min(10.0, x))

    return (clamp(lateral_a * lateral_b), clamp(spinning_a * lateral_b + spinning_b * lateral_a),
            clamp(rolling_a * lateral_b + rolling_b * lateral_a))


def safe_name(object_id: str) -> str:
    """An MJCF-safe name for a manifest id: ``ycb/003_cracker_box`` -> ``ycb_003_cracker_box``."""
    return re.sub(r"[^A-Za-z0-9_]", "_", object_id)


def quat_wxyz(q_xyzw: Any) -> np.ndarray:
    """(4,) xyzw (PyBullet) -> (4,) wxyz (MuJoCo)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    return np.array([q[3], q[0], q[1], q[2]])


def _inertial_xml(entry: dict[str, Any]) -> str:
    """``<inertial>`` from the manifest: mass, COM and the full inertia tensor about the COM."""
    where = entry.get("id", "?")
    try:
        mass = float(entry["mass_kg"])
        com = np.asarray(entry["com"], dtype=np.float64).reshape(3)
        inertia = np.asarray(entry["inertia"], dtype=np.float64).reshape(3, 3)
    except (KeyError, TypeError, ValueError) as e:
        raise CurateError(f"object {where}: mass_kg, com [3] and inertia [3x3] are needed ({e})") from e
    if not (mass > 0 and np.isfinite(com).all() and np.isfinite(inertia).all()):
        raise CurateError(f"object {where}: mass, com and inertia must be finite and the mass positive")
    full = (inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2])
    return f'<inertial pos="{_v(*com)}" mass="{_f(mass)}" fullinertia="{_v(*full)}"/>'


def object_assets_xml(prefix: str, hull_files: list[str], visual_file: str | None) -> str:
    """``<mesh>`` assets named ``<prefix>_hull_<i>`` (and ``<prefix>_visual``)."""
    out = [f'    <mesh name="{prefix}_hull_{i}" file="{f}"/>\n' for i, f in enumerate(hull_files)]
    if visual_file:
        out.append(f'    <mesh name="{prefix}_visual" file="{visual_file}"/>\n')
    return "".join(out)


def object_body_xml(
    prefix: str, entry: dict[str, Any], n_hulls: int, pos: Any, quat_xyzw: Any,
    contact: ContactSettings, visual: bool = True, indent: str = "    ", contact_params: str = "",
) -> str:
    """One free body ``<prefix>`` at ``pos``/``quat_xyzw`` (the object frame in the world).

    ``contact_params`` (``solref``/``solimp`` attributes, ``MujocoConfig.contact_params``)
    goes on every hull; with ``priority`` 1 they are the parameters of the hull's contacts.
    """
    fr = f"{_f(contact.sliding)} {_f(contact.torsional)} {_f(contact.rolling)}"
    prio = f'priority="1" {contact_params}' if contact_params else 'priority="1"'
    lines = [f'{indent}<body name="{prefix}" pos="{_v(*pos)}" quat="{_v(*quat_wxyz(quat_xyzw))}">\n',
             f'{indent}  <freejoint name="{prefix}_free"/>\n',
             f"{indent}  {_inertial_xml(entry)}\n"]
    for i in range(n_hulls):
        lines.append(
            f'{indent}  <geom name="{prefix}_hull_{i}" type="mesh" mesh="{prefix}_hull_{i}" '
            f'group="{OBJECT_GROUP}" contype="1" conaffinity="3" {prio} condim="{contact.condim}" '
            f'friction="{fr}" mass="0" rgba="0.9 0.6 0.3 0.5"/>\n')
    if visual:
        lines.append(
            f'{indent}  <geom name="{prefix}_visual" type="mesh" mesh="{prefix}_visual" '
            f'group="{VISUAL_GROUP}" contype="0" conaffinity="0" mass="0" rgba="0.8 0.8 0.8 1"/>\n')
    lines.append(f"{indent}</body>\n")
    return "".join(lines)


# --------------------------------------------------------------------------- grippers
def _box_geom(name: str, half: tuple[float, float, float], pos: tuple[float, float, float], rgba: str) -> str:
    return (f'<geom name="{name}" type="box" size="{_v(*half)}" pos="{_v(*pos)}" '
            f'{GRIPPER_CONTACT} rgba="{rgba}" mass="0"/>')


def _inertial(m: float, ixx: float, iyy: float, izz: float, pos=(0.0, 0.0, 0.0)) -> str:
    return f'<inertial pos="{_v(*pos)}" mass="{_f(m)}" diaginertia="{_v(ixx, iyy, izz)}"/>'


def gripper_body_xml(spec: GripperSpec, base: tuple[float, float, float], indent: str = "    ") -> str:
    """The gripper as MJCF bodies: ``mount`` welded at ``base`` (the URDF's fixed base),
    ``palm`` on the vertical slide ``lift``, then the pins ``pin_<i>`` (or jaws ``jaw_<j>``) on
    their slides. Geometry, masses and joint limits are those of ``curate.sim.gripper``'s URDF.

    Gripper geoms collide with objects but not with each other (``GRIPPER_CONTACT``).
    """
    a, d = spec.finger_area_m, spec.travel_m
    pin = spec.kind == "pin"
    outer = d + (spec.plate_thickness_m if pin else spec.jaw_thickness_m)
    top = a / 2
    i2 = indent + "  "
    i3 = i2 + "  "
    out = [f'{indent}<body name="mount" pos="{_v(*base)}">\n',
           f"{i2}{_inertial(1.0, 1e-3, 1e-3, 1e-3)}\n",
           f'{i2}<body name="palm" gravcomp="1">\n',
           f'{i3}<joint name="lift" type="slide" axis="0 0 1" range="0 {_f(spec.lift_range_m)}"/>\n',
           f"{i3}{_inertial(0.5, *_box_inertia(0.5, a, 2 * outer, a))}\n",
           f"{i3}" + _box_geom("palm_bridge", ((a + 0.01) / 2, outer, spec.palm_thickness_m / 2),
                              (0, 0, top + spec.palm_thickness_m / 2), "0.3 0.3 0.3 1") + "\n"]
    if pin:
        t = spec.plate_thickness_m
        for k, s in enumerate((1.0, -1.0)):
            out.append(f"{i3}" + _box_geom(f"plate_{k}", ((a + 0.01) / 2, t / 2, a / 2), (0, s * (d + t / 2), 0),
                                           "0.55 0.55 0.6 1") + "\n")
        out.append(_pins_xml(spec, i3))
    else:
        out.append(_jaws_xml(spec, i3))
    out.append(f"{i2}</body>\n{indent}</body>\n")
    return "".join(out)


def _pins_xml(spec: GripperSpec, indent: str) -> str:
    faces, signs = pin_layout(spec)
    r, d = spec.tip_radius_m, spec.travel_m
    shaft = spec.pin_length_m - r
    dia = 2 * r
    inert = _inertial(spec.pin_mass_kg, *_box_inertia(spec.pin_mass_kg, dia, spec.pin_length_m, dia))
    out = []
    for i, (p, s) in enumerate(zip(faces, signs)):
        # Body frame = the tip sphere's centre at extension 0, r behind the face (as the URDF).
        c = (p[0], p[1] + s * r, p[2])
        out.append(
            f'{indent}<body name="pin_{i}" pos="{_v(*c)}" gravcomp="1">\n'
            f'{indent}  <joint name="pin_{i}" type="slide" axis="{_v(0, -s, 0)}" range="0 {_f(d)}"/>\n'
            f"{indent}  {inert}\n"
            f'{indent}  <geom name="pin_{i}_tip" type="sphere" size="{_f(r)}" {GRIPPER_CONTACT} '
            'rgba="0.85 0.45 0.1 1" mass="0"/>\n'
            f'{indent}  <geom name="pin_{i}_shaft" type="cylinder" size="{_f(spec.shaft_radius_m)}" '
            f'fromto="0 0 0 0 {_f(s * shaft)} 0" {GRIPPER_CONTACT} rgba="0.7 0.7 0.7 1" mass="0"/>\n'
            f"{indent}</body>\n")
    return "".join(out)


def _jaws_xml(spec: GripperSpec, indent: str) -> str:
    d = spec.travel_m
    w, h, t = spec.jaw_width_m, spec.jaw_height_m, spec.jaw_thickness_m
    zc = -spec.finger_area_m / 2 + h / 2
    out = []
    for j, s in enumerate((1.0, -1.0)):
        inert_j = _inertial(0.05, *_box_inertia(0.05, w, t, h), pos=(0, s * t / 2, zc))
        if spec.finger_meshes:
            geoms = _finger_geoms_xml(spec, j, indent + "  ")
        else:
            geoms = f"{indent}  " + _box_geom(f"jaw_{j}_face", (w / 2, t / 2, h / 2), (0, s * t / 2, zc), "0.2 0.4 0.8 1") + "\n"
        out.append(
            f'{indent}<body name="jaw_{j}" pos="{_v(0, s * d, 0)}" gravcomp="1">\n'
            f'{indent}  <joint name="jaw_{j}" type="slide" axis="{_v(0, -s, 0)}" range="0 {_f(d)}"/>\n'
            f"{indent}  {inert_j}\n"
            + geoms +
            f"{indent}</body>\n")
    return "".join(out)


def _finger_geoms_xml(spec: GripperSpec, jaw: int, indent: str) -> str:
    """An imprint finger on jaw ``jaw``: one collision mesh geom per hull, the visual mesh in
    the visual group (the assets of :func:`gripper_assets_xml`)."""
    _visual, hulls = spec.finger_meshes[jaw]
    out = [f'{indent}<geom name="jaw_{jaw}_hull_{i}" type="mesh" mesh="jaw_{jaw}_hull_{i}" '
           f'{GRIPPER_CONTACT} rgba="0.2 0.4 0.8 0.5" mass="0"/>\n' for i in range(len(hulls))]
    out.append(f'{indent}<geom name="jaw_{jaw}_visual" type="mesh" mesh="jaw_{jaw}_visual" '
               f'group="{VISUAL_GROUP}" contype="0" conaffinity="0" mass="0" rgba="0.2 0.4 0.8 1"/>\n')
    return "".join(out)


def gripper_assets_xml(spec: GripperSpec, indent: str = "    ") -> str:
    """``<mesh>`` assets the gripper's bodies need: the imprint fingers' (``jaw_<j>_hull_<i>``,
    ``jaw_<j>_visual``) with the files of ``spec.finger_meshes``; nothing for the flat jaws
    and the pin grippers."""
    out = []
    for j, (visual, hulls) in enumerate(spec.finger_meshes):
        out += [f'{indent}<mesh name="jaw_{j}_hull_{i}" file="{h}"/>\n' for i, h in enumerate(hulls)]
        out.append(f'{indent}<mesh name="jaw_{j}_visual" file="{visual}"/>\n')
    return "".join(out)


def drive_joint_names(spec: GripperSpec) -> list[str]:
    """Names of the drive joints (and of their actuators), in slot-drive order."""
    return [f"pin_{i}" for i in range(spec.n_pins)] if spec.kind == "pin" else ["jaw_0", "jaw_1"]


def gripper_actuators_xml(spec: GripperSpec, drive_force_n: float, stiffness_m: float = 0.0005,
                          lift_kp: float = 2.0e4, indent: str = "    ") -> str:
    """``position`` actuators: ``lift`` (force ``spec.lift_force_n``) and one per drive joint
    with ``forcerange`` = +-``drive_force_n``. The drive's gain reaches the full force
    ``stiffness_m`` short of its setpoint, critically damped (``dampratio`` 1)."""
    kp = drive_force_n / stiffness_m
    out = [f'{indent}<position name="lift" joint="lift" kp="{_f(lift_kp)}" dampratio="1" '
           f'forcerange="{_v(-spec.lift_force_n, spec.lift_force_n)}" ctrlrange="0 {_f(spec.lift_range_m)}"/>\n']
    for name in drive_joint_names(spec):
        out.append(f'{indent}<position name="{name}" joint="{name}" kp="{_f(kp)}" dampratio="1" '
                   f'forcerange="{_v(-drive_force_n, drive_force_n)}" ctrlrange="0 {_f(spec.travel_m)}"/>\n')
    return "".join(out)


def gripper_mjcf(spec: GripperSpec) -> str:
    """A standalone MJCF of the gripper, mounted top-down over the origin at its start height
    (the finger area's bottom edge ``ground_clearance_m`` above z = 0)."""
    assets = gripper_assets_xml(spec)
    return (f'<mujoco model="{spec.name()}">\n  <compiler angle="radian" autolimits="true"/>\n'
            + (f"  <asset>\n{assets}  </asset>\n" if assets else "")
            + "  <worldbody>\n" + gripper_body_xml(spec, (0.0, 0.0, spec.center_height_m))
            + "  </worldbody>\n  <actuator>\n" + gripper_actuators_xml(spec, spec.pin_force_n)
            + "  </actuator>\n</mujoco>\n")


# --------------------------------------------------------------------------- export
