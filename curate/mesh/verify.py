"""Verify stage: drop the written URDF on a plane in PyBullet and check it behaves as built.

The URDF is loaded exactly as a user will load it (``URDF_USE_INERTIA_FROM_FILE``, link frame
at the origin, which is the resting pose), so this checks the files on disk, not the arrays
the pipeline held in memory.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from curate.bullet import import_pybullet
from curate.config import VerifyConfig
from curate.errors import StageError

TIME_STEP = 1.0 / 240.0

# The plane's own lateral friction. PyBullet multiplies the two bodies' frictions, so 1.0 makes
# the drop use the object's URDF friction as is; rolling friction combines the same way.
PLANE_FRICTION = 1.0

# Relative tolerance of the mass check: the URDF stores 12 significant digits.
_MASS_RTOL = 1e-6


def verify_object(
    urdf_path: Path,
    mass_kg: float,
    box_size_m: float,
    cfg: VerifyConfig,
    *,
    position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
) -> dict[str, Any]:
    """Drop test of one object URDF.

    Args:
        urdf_path: the object's URDF.
        mass_kg: the mass it must have.
        box_size_m: the largest side its collision shape's axis-aligned box must have, in the
            loading pose.
        cfg: duration and limits of the drop.
        position, quaternion: where to put the link frame (PyBullet order ``x, y, z, w``);
            the default identity is the resting pose the pipeline builds.

    Returns:
        The measured values: ``drift_m`` (xy distance the COM moved, at the end),
        ``max_drift_m`` (largest during the drop), ``rotation_deg`` and ``max_rotation_deg``
        (same for the orientation), ``penetration_m`` (deepest point below the ground at the
        end), ``start_height_m`` (lowest collision vertex at load, ideally 0), ``extent_m``
        (largest side of the collision shape's box), ``extents_m`` (all three), ``mass_kg``
        (PyBullet's), ``inertia_diag`` (PyBullet's principal moments), ``hull_count``,
        ``final_speed_mps``, ``final_spin_dps`` and ``steps``.

    Raises:
        StageError: ``("verify", reason)`` when the URDF does not load or any check fails;
            the reason lists every failed check with its measured value and limit.
    """
    p = import_pybullet()
    path = Path(urdf_path)
    if not path.is_file():
        raise StageError("verify", f"{path}: URDF not found")
    client = p.connect(p.DIRECT)
    if client < 0:
        raise StageError("verify", f"{path}: could not start a PyBullet client")
    try:
        return _drop(p, client, path, mass_kg, box_size_m, cfg, position, quaternion)
    finally:
        p.disconnect(physicsClientId=client)


def _drop(
    p: Any,
    cid: int,
    path: Path,
    mass_kg: float,
    box_size_m: float,
    cfg: VerifyConfig,
    position: tuple[float, float, float],
    quaternion: tuple[float, float, float, float],
) -> dict[str, Any]:
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    p.setTimeStep(TIME_STEP, physicsClientId=cid)
    plane_shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
    plane = p.createMultiBody(0, plane_shape, physicsClientId=cid)
    p.changeDynamics(plane, -1, lateralFriction=PLANE_FRICTION, physicsClientId=cid)
    try:
        body = p.loadURDF(
            str(path),
            basePosition=list(position),
            baseOrientation=list(quaternion),
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=cid,
        )
    except p.error as e:
        raise StageError("verify", f"{path}: PyBullet cannot load the URDF ({e})") from e

    info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
    sim_mass = float(info[0])
    inertia_diag = [float(x) for x in info[2]]
    hull_count = len(p.getCollisionShapeData(body, -1, physicsClientId=cid))

    pos0, orn0 = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    local = _collision_vertices(p, cid, body)
    world0 = _to_world(local, pos0, orn0)
    extents = world0.max(axis=0) - world0.min(axis=0)
    extent = float(extents.max())

    steps = int(round(cfg.settle_s / TIME_STEP))
    max_drift = 0.0
    max_rot = 0.0
    for _ in range(steps):
        p.stepSimulation(physicsClientId=cid)
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        max_drift = max(max_drift, math.hypot(pos[0] - pos0[0], pos[1] - pos0[1]))
        max_rot = max(max_rot, _angle_deg(orn0, orn))
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    drift = math.hypot(pos[0] - pos0[0], pos[1] - pos0[1])
    rotation = _angle_deg(orn0, orn)
    lin, ang = p.getBaseVelocity(body, physicsClientId=cid)

    lowest = float(_to_world(local, pos, orn)[:, 2].min())
    contacts = p.getContactPoints(body, plane, physicsClientId=cid)
    deepest_contact = min((c[8] for c in contacts), default=0.0)
    penetration = max(0.0, -lowest, -float(deepest_contact))

    report: dict[str, Any] = {
        "drift_m": drift,
        "max_drift_m": max_drift,
        "rotation_deg": rotation,
        "max_rotation_deg": max_rot,
        "penetration_m": penetration,
        "start_height_m": float(world0[:, 2].min()),
        "extent_m": extent,
        "extents_m": [float(x) for x in extents],
        "mass_kg": sim_mass,
        "inertia_diag": inertia_diag,
        "hull_count": hull_count,
        "final_speed_mps": float(np.linalg.norm(lin)),
        "final_spin_dps": math.degrees(float(np.linalg.norm(ang))),
        "steps": steps,
    }

    problems = []
    if not math.isclose(sim_mass, mass_kg, rel_tol=_MASS_RTOL):
        problems.append(f"mass {sim_mass:.6g} kg, expected {mass_kg:.6g} kg")
    rel = abs(extent - box_size_m) / box_size_m
    if rel > cfg.extent_tolerance:
        problems.append(
            f"largest extent {extent * 1000:.3f} mm is {rel:.2%} off {box_size_m * 1000:.3f} mm "
            f"(limit {cfg.extent_tolerance:.2%})"
        )
    if drift > cfg.max_drift_m:
        problems.append(
            f"COM drifted {drift * 1000:.2f} mm in xy (limit {cfg.max_drift_m * 1000:.2f} mm)"
        )
    if rotation > cfg.max_rotation_deg:
        problems.append(f"rotated {rotation:.1f} deg (limit {cfg.max_rotation_deg:.1f} deg)")
    if penetration > cfg.max_penetration_m:
        problems.append(
            f"penetrates the ground by {penetration * 1000:.2f} mm "
            f"(limit {cfg.max_penetration_m * 1000:.2f} mm)"
        )
    if problems:
        raise StageError("verify", f"{path.name}: " + "; ".join(problems))
    return report


def _collision_vertices(p: Any, cid: int, body: int) -> np.ndarray:
    """Vertices ``(n, 3)`` of all the base's collision hulls, in its COM frame.

    The AABB PyBullet reports is padded by its contact threshold (measured 2-4 mm), which is
    larger than the 1% size tolerance, so the extent comes from the hull vertices instead.
    """
    count, verts = p.getMeshData(body, -1, physicsClientId=cid)
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    if count == 0 or len(v) == 0:
        raise StageError("verify", "PyBullet reports no collision vertices for the object")
    return v


def _to_world(local: np.ndarray, pos: Any, orn: Any) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(np.asarray(orn, dtype=np.float64)).as_matrix()
    return local @ rot.T + np.asarray(pos, dtype=np.float64)


def _angle_deg(q0: Any, q1: Any) -> float:
    """Angle of the rotation between two unit quaternions, degrees."""
    d = abs(float(np.dot(np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64))))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


def body_extents(p: Any, cid: int, body: int) -> np.ndarray:
    """Axis-aligned extents ``(3,)`` of a loaded body's collision hulls in the world, metres.

    From the hull vertices, not ``getAABB``, which is padded by the contact threshold.
    """
    pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    world = _to_world(_collision_vertices(p, cid, body), pos, orn)
    return world.max(axis=0) - world.min(axis=0)
