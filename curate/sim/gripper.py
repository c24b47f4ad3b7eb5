"""URDF generation for the pin-pression gripper and the WSG50 flat-finger baseline.

Both grippers share one frame convention (see ``docs/gripper.md``):

- The URDF's fixed base link ``mount`` is loaded at the grasp centre, top-down: world z up.
- A vertical prismatic joint ``lift`` carries the ``palm`` link; lifting is that joint.
- The two fingers face each other across the y axis. Finger ``sign`` +1 sits at +y and pushes
  towards -y, finger -1 the opposite way.
- The palm frame's origin is the centre of the finger area, ``finger_area_m / 2`` above the
  area's bottom edge, which is ``ground_clearance_m`` above the ground.

A pin at extension 0 is flush with its finger face (its tip's front point lies on the face); at
full travel the two opposing tips meet on the centre plane, which is what fixes the finger
spacing: each face is ``travel_m`` from the centre plane.

The text written is a pure function of the parameters (fixed float formatting, fixed order), so
the cache file name, a hash of the text, is stable across runs and machines.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from curate.errors import CurateError

GRIDS = (3, 4, 5)


@dataclass(frozen=True)
class GripperSpec:
    """Geometry and drive of one gripper model. Lengths in metres, forces in newtons."""

    kind: str = "pin"
    """``"pin"`` (pin-pression) or ``"wsg50"`` (flat parallel jaw)."""
    grid: int = 4
    """Pins per finger side (3, 4 or 5): ``grid x grid`` pins per finger, over the same area."""
    finger_area_m: float = 0.075
    """Side of the square finger area the pins are spread over, tip edge to tip edge. 5 x 5 tips
    of 1.4 cm diameter need at least 7.0 cm; 7.5 cm leaves 1.25 mm between 5x5 tips and covers
    a 5.5 cm object."""
    pin_length_m: float = 0.06
    """Pin length from the tip's front point to the back end (paper: 6 cm)."""
    tip_radius_m: float = 0.007
    """Radius of the sphere at each pin tip (paper: 0.7 cm)."""
    shaft_radius_m: float = 0.004
    """Radius of the cylindrical pin shaft behind the tip."""
    travel_m: float = 0.055
    """Prismatic travel of each pin (paper: 0-5.5 cm); also half the open finger gap."""
    pin_force_n: float = 0.5
    """Largest force one pin's drive applies (for ``wsg50``: one jaw's force)."""
    pin_velocity_mps: float = 0.25
    """Largest pin (or jaw) speed. 0.25 m/s moves 1 mm per 1/240 s step, well under the tip
    radius, so a tip cannot skip through a 5 cm object in one step (bullet3 #2959)."""
    pin_mass_kg: float = 0.005
    """Mass of one pin."""
    plate_thickness_m: float = 0.015
    """Thickness of a pin finger's plate; it houses a retracted tip (2 x 0.7 cm)."""
    ground_clearance_m: float = 0.002
    """Height of the finger area's bottom edge (and of the lowest tips' bottoms) above the
    ground at the start pose."""
    palm_thickness_m: float = 0.01
    """Thickness of the palm bridge above the finger area."""
    jaw_width_m: float = 0.030
    """WSG50 flat finger width along x (Weiss WSG-FMF finger: 30 mm)."""
    jaw_height_m: float = 0.073
    """WSG50 flat finger length along z (WSG-FMF: 73 mm)."""
    jaw_thickness_m: float = 0.023
    """WSG50 flat finger thickness along y (WSG-FMF: 23 mm)."""
    lift_range_m: float = 0.5
    """Upper limit of the lift joint."""
    lift_force_n: float = 500.0
    """Force of the lift drive (stiff: the arm is not what is being studied)."""
    finger_meshes: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """Imprint fingers in place of the WSG50's flat pads (``curate.sim.fingers``, docs/fingers.md):
    empty for the flat jaws, else one ``(visual, (hull, ...))`` per jaw, ``jaw_0`` (at +y)
    first, OBJ files in that jaw's link frame. The jaws' joints, limits and inertia stay the
    flat jaws'."""

    def __post_init__(self) -> None:
        if self.kind not in ("pin", "wsg50"):
            raise CurateError(f"gripper kind must be 'pin' or 'wsg50', not {self.kind!r}")
        if self.finger_meshes and (self.kind != "wsg50" or len(self.finger_meshes) != 2
                                   or any(not hulls for _, hulls in self.finger_meshes)):
            raise CurateError("finger_meshes needs the wsg50 kind and two (visual, hulls) jaws with a hull each")
        if self.grid not in GRIDS:
            raise CurateError(f"pin grid must be one of {GRIDS}, not {self.grid}")
        if self.pin_force_n <= 0 or self.travel_m <= 0:
            raise CurateError("gripper force and travel must be positive")

    @property
    def n_pins(self) -> int:
        """Pins on both fingers (the action and feature slots; virtual for ``wsg50``)."""
        return 2 * self.grid * self.grid

    @property
    def pitch_m(self) -> float:
        """Distance between neighbouring pin centres (outer tips flush with the area's edges)."""
        return (self.finger_area_m - 2 * self.tip_radius_m) / (self.grid - 1)

    @property
    def center_height_m(self) -> float:
        """Height of the palm frame (centre of the finger area) above the ground at the start."""
        return self.ground_clearance_m + self.finger_area_m / 2

    def name(self) -> str:
        """A short stable name used in the cache file name."""
        if self.kind == "pin":
            return f"pin{self.grid}x{self.grid}"
        return "wsg50-imprint" if self.finger_meshes else "wsg50"


def pin_layout(spec: GripperSpec) -> tuple[np.ndarray, np.ndarray]:
    """Pin slots in the palm frame.

    Returns:
        faces: (n_pins, 3) float64, the front point of each tip at extension 0 (on the finger
            face), palm frame.
        signs: (n_pins,) float64, the finger sign (+1 at +y pushing towards -y, -1 opposite).

    Slot order: finger +1 first, then finger -1; within a finger row-major from the bottom row
    (low z) up, columns from -x to +x. Slot i is action index i and feature one-hot i.
    """
    g = spec.grid
    # Edge to edge: the outer tips touch the area's border, so every grid reaches as low (and
    # as wide) as every other, and the density sweep does not also change the reach.
    half = spec.finger_area_m / 2 - spec.tip_radius_m
    offsets = np.linspace(-half, half, g)
    faces, signs = [], []
    for s in (1.0, -1.0):
        for z in offsets:
            for x in offsets:
                faces.append((x, s * spec.travel_m, z))
                signs.append(s)
    return np.asarray(faces, dtype=np.float64), np.asarray(signs, dtype=np.float64)


def _f(x: float) -> str:
    # Fixed formatting keeps the URDF text (and so its cache hash) identical everywhere.
    v = float(x)
    if abs(v) < 5e-13:
        v = 0.0
    return f"{v:.9g}"


def _v(*xs: float) -> str:
    return " ".join(_f(x) for x in xs)


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (
        m * (sy * sy + sz * sz) / 12,
        m * (sx * sx + sz * sz) / 12,
        m * (sx * sx + sy * sy) / 12,
    )


def _inertial(m: float, ixx: float, iyy: float, izz: float, xyz=(0.0, 0.0, 0.0)) -> str:
    return (
        f'    <inertial><origin xyz="{_v(*xyz)}" rpy="0 0 0"/><mass value="{_f(m)}"/>'
        f'<inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>'
        "</inertial>\n"
    )


def _box(size: tuple[float, float, float], xyz: tuple[float, float, float], rgba: str) -> str:
    geom = f'<geometry><box size="{_v(*size)}"/></geometry>'
    org = f'<origin xyz="{_v(*xyz)}" rpy="0 0 0"/>'
    return (
        f"    <visual>{org}{geom}<material name=\"m{rgba.replace(' ', '_')}\"><color rgba=\"{rgba}\"/></material></visual>\n"
        f"    <collision>{org}{geom}</collision>\n"
    )


def _mesh_geoms(visual: str, hulls: tuple[str, ...], rgba: str) -> str:
    """An imprint finger's visual mesh and one collision element per convex hull (PyBullet
    makes each collision OBJ one convex shape, as it does for the objects' hulls)."""
    org = '<origin xyz="0 0 0" rpy="0 0 0"/>'
    out = (f'    <visual>{org}<geometry><mesh filename={_xml_attr(visual)} scale="1 1 1"/></geometry>'
           f"<material name=\"m{rgba.replace(' ', '_')}\"><color rgba=\"{rgba}\"/></material></visual>\n")
    for h in hulls:
        out += f'    <collision>{org}<geometry><mesh filename={_xml_attr(h)} scale="1 1 1"/></geometry></collision>\n'
    return out


def _xml_attr(text: str) -> str:
    from xml.sax.saxutils import quoteattr

    return quoteattr(str(text))


def _palm_link(spec: GripperSpec, half_gap: float, outer: float, with_plates: bool) -> str:
    """The palm bridge (and, for the pin gripper, both finger plates) in the palm frame."""
    a = spec.finger_area_m
    top = a / 2
    bridge_y = 2 * outer
    body = ""
    body += _box((a + 0.01, bridge_y, spec.palm_thickness_m), (0, 0, top + spec.palm_thickness_m / 2), "0.3 0.3 0.3 1")
    if with_plates:
        t = spec.plate_thickness_m
        for s in (1.0, -1.0):
            body += _box((a + 0.01, t, a), (0, s * (half_gap + t / 2), 0), "0.55 0.55 0.6 1")
    m = 0.5
    ixx, iyy, izz = _box_inertia(m, a, bridge_y, a)
    return '  <link name="palm">\n' + _inertial(m, ixx, iyy, izz) + body + "  </link>\n"


def pin_gripper_urdf(spec: GripperSpec) -> str:
    """URDF text of the pin-pression gripper described by ``spec`` (``spec.kind == "pin"``)."""
    if spec.kind != "pin":
        raise CurateError("pin_gripper_urdf needs a spec with kind='pin'")
    faces, signs = pin_layout(spec)
    r, d = spec.tip_radius_m, spec.travel_m
    shaft = spec.pin_length_m - r
    out = [f'<?xml version="1.0"?>\n<robot name="{spec.name()}">\n']
    out.append('  <link name="mount">\n' + _inertial(1.0, 1e-3, 1e-3, 1e-3) + "  </link>\n")
    out.append(_palm_link(spec, d, d + spec.plate_thickness_m, with_plates=True))
    out.append(_lift_joint(spec))
    dia = 2 * r
    pin_i = _inertial(spec.pin_mass_kg, *_box_inertia(spec.pin_mass_kg, dia, spec.pin_length_m, dia))
    for i, (p, s) in enumerate(zip(faces, signs)):
        # The link frame is the tip sphere's centre at extension 0: r behind the face.
        cx, cy, cz = p[0], p[1] + s * r, p[2]
        shaft_y = s * shaft / 2
        out.append(
            f'  <link name="pin_{i}">\n'
            + pin_i
            + f'    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{_f(r)}"/></geometry>'
            '<material name="tip"><color rgba="0.85 0.45 0.1 1"/></material></visual>\n'
            f'    <visual><origin xyz="0 {_f(shaft_y)} 0" rpy="1.57079633 0 0"/><geometry>'
            f'<cylinder radius="{_f(spec.shaft_radius_m)}" length="{_f(shaft)}"/></geometry>'
            '<material name="shaft"><color rgba="0.7 0.7 0.7 1"/></material></visual>\n'
            f'    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{_f(r)}"/></geometry></collision>\n'
            f'    <collision><origin xyz="0 {_f(shaft_y)} 0" rpy="1.57079633 0 0"/><geometry>'
            f'<cylinder radius="{_f(spec.shaft_radius_m)}" length="{_f(shaft)}"/></geometry></collision>\n'
            "  </link>\n"
            f'  <joint name="pin_{i}" type="prismatic">\n'
            f'    <parent link="palm"/><child link="pin_{i}"/>\n'
            f'    <origin xyz="{_v(cx, cy, cz)}" rpy="0 0 0"/><axis xyz="{_v(0, -s, 0)}"/>\n'
            f'    <limit lower="0" upper="{_f(d)}" effort="{_f(spec.pin_force_n)}" velocity="{_f(spec.pin_velocity_mps)}"/>\n'
            "  </joint>\n"
        )
    out.append("</robot>\n")
    return "".join(out)


def _lift_joint(spec: GripperSpec) -> str:
    return (
        '  <joint name="lift" type="prismatic">\n'
        '    <parent link="mount"/><child link="palm"/>\n'
        '    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>\n'
        f'    <limit lower="0" upper="{_f(spec.lift_range_m)}" effort="{_f(spec.lift_force_n)}" velocity="1"/>\n'
        "  </joint>\n"
    )


def wsg50_urdf(spec: GripperSpec) -> str:
    """URDF text of the WSG50 parallel jaw with flat fingers (``spec.kind == "wsg50"``).

    Each jaw is one prismatic link whose inner face starts ``travel_m`` from the centre plane
    (the WSG50's 110 mm stroke is 2 x 55 mm, the same open gap as the pin gripper). With
    ``spec.finger_meshes`` the jaws carry those imprint fingers instead of the flat boxes
    (same link frames, joints and inertia).
    """
    if spec.kind != "wsg50":
        raise CurateError("wsg50_urdf needs a spec with kind='wsg50'")
    d = spec.travel_m
    w, h, t = spec.jaw_width_m, spec.jaw_height_m, spec.jaw_thickness_m
    out = [f'<?xml version="1.0"?>\n<robot name="{spec.name()}">\n']
    out.append('  <link name="mount">\n' + _inertial(1.0, 1e-3, 1e-3, 1e-3) + "  </link>\n")
    out.append(_palm_link(spec, d, d + t, with_plates=False))
    out.append(_lift_joint(spec))
    m = 0.05
    ixx, iyy, izz = _box_inertia(m, w, t, h)
    # Jaws hang from the palm with their bottom at the finger area's bottom edge.
    zc = -spec.finger_area_m / 2 + h / 2
    for j, s in enumerate((1.0, -1.0)):
        out.append(
            f'  <link name="jaw_{j}">\n'
            + _inertial(m, ixx, iyy, izz, (0, s * t / 2, zc))
            + (_mesh_geoms(*spec.finger_meshes[j], "0.2 0.4 0.8 1") if spec.finger_meshes
               else _box((w, t, h), (0, s * t / 2, zc), "0.2 0.4 0.8 1"))
            + "  </link>\n"
            f'  <joint name="jaw_{j}" type="prismatic">\n'
            f'    <parent link="palm"/><child link="jaw_{j}"/>\n'
            f'    <origin xyz="{_v(0, s * d, 0)}" rpy="0 0 0"/><axis xyz="{_v(0, -s, 0)}"/>\n'
            f'    <limit lower="0" upper="{_f(d)}" effort="{_f(spec.pin_force_n)}" velocity="{_f(spec.pin_velocity_mps)}"/>\n'
            "  </joint>\n"
        )
    out.append("</robot>\n")
    return "".join(out)


def jaw_box(spec: GripperSpec, jaw: int) -> tuple[np.ndarray, np.ndarray]:
    """The flat WSG50 jaw ``jaw`` (0 at +y, 1 at -y) as :func:`wsg50_urdf` builds it: its box's
    centre and size (x width, y thickness, z height), metres, in the jaw's link frame. The link
    frame's origin is on the inner face, ``travel_m - extension`` from the palm's centre plane,
    with the palm's axes."""
    s = 1.0 if jaw == 0 else -1.0
    w, h, t = spec.jaw_width_m, spec.jaw_height_m, spec.jaw_thickness_m
    zc = -spec.finger_area_m / 2 + h / 2
    return np.array([0.0, s * t / 2, zc]), np.array([w, t, h])


def gripper_urdf(spec: GripperSpec) -> str:
    """URDF text for either kind."""
    return pin_gripper_urdf(spec) if spec.kind == "pin" else wsg50_urdf(spec)


def cache_dir() -> Path:
    """Where generated files are cached: ``$CURATE_CACHE_DIR`` or ``~/.cache/curate``."""
    env = os.environ.get("CURATE_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "curate"


def write_gripper_urdf(spec: GripperSpec, directory: Path | None = None) -> Path:
    """Write the URDF for ``spec`` into the cache (once) and return its path.

    The file name carries a hash of the text, so different parameters never share a file and
    a file, once written, never changes. Writes go through a temporary file and a rename, so
    parallel workers can race safely.
    """
    text = gripper_urdf(spec)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    d = Path(directory) if directory is not None else cache_dir() / "grippers"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{spec.name()}-{digest}.urdf"
    if not path.exists():
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path
