"""The PyBullet scene of one episode: ground, one manifest object, one gripper.

Every episode builds a fresh world (``resetSimulation`` then loading): about 50 ms, and bitwise
deterministic. ``saveState``/``restoreState`` is not used because it does not restore compound
shapes faithfully (bullet3 #4387).

Object poses are reported for the URDF link frame (the frame of the manifest's point cloud and
meshes), not PyBullet's centre-of-mass frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from curate.bullet import import_pybullet
from curate.errors import CurateError
from curate.sim.gripper import GripperSpec, pin_layout, write_gripper_urdf

# Collision-group bit that only the object carries, so rays can be told to see nothing else.
OBJECT_GROUP = 2


@dataclass
class PhysicsConfig:
    """Simulator settings shared by every episode (chosen by measurement, see docs/physics.md)."""

    physics_hz: int = 240
    """Physics steps per simulated second."""
    solver_iterations: int = 50
    """Constraint solver iterations per physics step."""
    object_lateral_friction: float = 0.2
    """Object's lateral friction (paper: 0.2); overrides the URDF's so sweeps can vary it."""
    object_rolling_friction: float = 0.001
    """Object's rolling friction (paper: 0.001)."""
    pin_lateral_friction: float = 1.0
    """Pins' (and jaws', palm's) lateral friction. PyBullet multiplies it with the object's."""
    pin_rolling_friction: float = 0.0
    """Gripper links' rolling friction. PyBullet combines rolling friction as
    ``r_a * mu_b + r_b * mu_a`` (not a product), so with 0 here a contact gets the object's
    0.001 times the pin's lateral friction. Fit2Form's fingers use 1 (``wsg50-f2f``)."""
    pin_spinning_friction: float = 0.0
    """Gripper links' spinning (torsional) friction, combined as rolling friction is. PyBullet
    adds the spinning row only to contacts whose combined rolling friction is positive."""
    pin_friction_anchor: bool = False
    """PyBullet's friction anchor on every gripper link (``frictionAnchor=1``)."""
    ground_lateral_friction: float = 1.0
    """Ground plane's lateral friction (plane.urdf's own value)."""
    grasp_xy: tuple[float, float] = (0.0, 0.0)
    """World xy of the grasp centre: the object's box centre and the gripper's axis."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Further ``setPhysicsEngineParameter`` keywords, for experiments."""


@dataclass
class Scene:
    """Handles into one built world. All arrays are in the world frame unless said otherwise."""

    client: int
    plane: int
    obj: int
    gripper: int
    spec: GripperSpec
    lift_joint: int
    drive_joints: list[int]
    """Pin joints (pin gripper, one per slot) or the two jaw joints (wsg50)."""
    slot_drive: np.ndarray
    """(n_pins,) int: index into ``drive_joints`` that moves each pin slot."""
    link_slot: dict[int, int]
    """Gripper link index -> pin slot; links not in it (palm, jaws) report slot -1."""
    faces_palm: np.ndarray
    """(n_pins, 3) float64: tip front points at extension 0, palm frame."""
    signs: np.ndarray
    """(n_pins,) float64: finger sign of each slot."""
    object_inertial: tuple[tuple[float, float, float], tuple[float, float, float, float]]
    """The object's COM frame in its URDF link frame (position, quaternion xyzw)."""
    start_object_z: float
    """Link-frame height of the object after loading."""
    drive_force_n: float
    """Force of each drive joint as set."""


def connect() -> int:
    """A new headless PyBullet client."""
    p = import_pybullet()
    return p.connect(p.DIRECT)


def disconnect(client: int) -> None:
    p = import_pybullet()
    try:
        p.disconnect(physicsClientId=client)
    except p.error:
        pass


def _yaw_quat(deg: float) -> tuple[float, float, float, float]:
    h = math.radians(deg) / 2
    return (0.0, 0.0, math.sin(h), math.cos(h))


def object_start_pose(
    entry: dict[str, Any], points: np.ndarray, yaw_deg: float, grasp_xy: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Where to load the object's URDF: its resting pose turned by ``yaw_deg`` about the
    vertical, then shifted in xy so the box around its point cloud is centred on the grasp.

    Args:
        entry: manifest object entry (uses ``resting_pose``).
        points: (n, 3) float, the object's point cloud in its own frame.

    Returns: position (3,) and quaternion (4,) xyzw, float64.
    """
    p = import_pybullet()
    rp = entry.get("resting_pose") or {}
    pos = np.asarray(rp.get("position", [0.0, 0.0, 0.0]), dtype=np.float64)
    quat = rp.get("quaternion", [0.0, 0.0, 0.0, 1.0])
    if pos.shape != (3,) or len(quat) != 4:
        raise CurateError(f"object {entry.get('id')}: resting_pose needs position [3] and quaternion [4]")
    q = p.multiplyTransforms((0, 0, 0), _yaw_quat(yaw_deg), (0, 0, 0), quat)[1]
    rot = np.asarray(p.getMatrixFromQuaternion(q), dtype=np.float64).reshape(3, 3)
    world = points.astype(np.float64) @ rot.T + pos
    centre = (world.min(axis=0) + world.max(axis=0)) / 2
    pos = pos.copy()
    pos[0] += grasp_xy[0] - centre[0]
    pos[1] += grasp_xy[1] - centre[1]
    return pos, np.asarray(q, dtype=np.float64)


def build_scene(
    client: int,
    urdf: Path,
    spec: GripperSpec,
    physics: PhysicsConfig,
    position: np.ndarray,
    quaternion: np.ndarray,
    drive_force_n: float,
    gripper_dir: Path | None = None,
) -> Scene:
    """Reset ``client`` and load the plane, the object at ``position``/``quaternion`` (URDF
    link frame) and the gripper at its top-down start pose over ``physics.grasp_xy``.

    Args:
        urdf: the object's URDF (inertia taken from the file, not recomputed by PyBullet).
        drive_force_n: force of each pin drive (pin gripper) or each jaw (wsg50).
    """
    import pybullet_data

    p = import_pybullet()
    c = client
    p.resetSimulation(physicsClientId=c)
    p.setGravity(0, 0, -9.81, physicsClientId=c)
    p.setPhysicsEngineParameter(
        fixedTimeStep=1.0 / physics.physics_hz,
        numSolverIterations=physics.solver_iterations,
        numSubSteps=0,
        deterministicOverlappingPairs=1,
        physicsClientId=c,
        **physics.extra,
    )
    plane = p.loadURDF(str(Path(pybullet_data.getDataPath()) / "plane.urdf"), physicsClientId=c)
    p.changeDynamics(plane, -1, lateralFriction=physics.ground_lateral_friction, physicsClientId=c)
    if not Path(urdf).is_file():
        raise CurateError(f"{urdf}: object URDF not found")
    try:
        obj = p.loadURDF(
            str(urdf), basePosition=[float(v) for v in position],
            baseOrientation=[float(v) for v in quaternion],
            flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c,
        )
    except p.error as e:
        raise CurateError(f"{urdf}: PyBullet cannot load this URDF ({e})") from e
    n_obj_links = p.getNumJoints(obj, physicsClientId=c)
    for link in range(-1, n_obj_links):
        p.changeDynamics(
            obj, link, lateralFriction=physics.object_lateral_friction,
            rollingFriction=physics.object_rolling_friction, physicsClientId=c,
        )
        # Group 1 keeps the default pairs colliding; the extra bit lets rays see the object only.
        p.setCollisionFilterGroupMask(obj, link, 1 | OBJECT_GROUP, -1, physicsClientId=c)
    info = p.getDynamicsInfo(obj, -1, physicsClientId=c)
    inertial = (tuple(info[3]), tuple(info[4]))

    gpath = write_gripper_urdf(spec, gripper_dir)
    base = (physics.grasp_xy[0], physics.grasp_xy[1], spec.center_height_m)
    grip = p.loadURDF(str(gpath), basePosition=base, useFixedBase=True, physicsClientId=c)
    names = {}
    for j in range(p.getNumJoints(grip, physicsClientId=c)):
        names[p.getJointInfo(grip, j, physicsClientId=c)[1].decode()] = j
    lift = names["lift"]
    faces, signs = pin_layout(spec)
    n = len(signs)
    if spec.kind == "pin":
        drives = [names[f"pin_{i}"] for i in range(n)]
        slot_drive = np.arange(n)
        link_slot = {j: i for i, j in enumerate(drives)}
    else:
        drives = [names["jaw_0"], names["jaw_1"]]
        slot_drive = np.where(signs > 0, 0, 1)
        link_slot = {}
    for link in range(-1, p.getNumJoints(grip, physicsClientId=c)):
        p.changeDynamics(
            grip, link, lateralFriction=physics.pin_lateral_friction,
            rollingFriction=physics.pin_rolling_friction,
            spinningFriction=physics.pin_spinning_friction, physicsClientId=c,
        )
        # Checked because changeDynamics ignores a whole call on a link silently when it also
        # carries a base-only keyword (linearDamping, angularDamping).
        got = p.getDynamicsInfo(grip, link, physicsClientId=c)[1]
        if abs(got - physics.pin_lateral_friction) > 1e-9:
            raise CurateError(f"PyBullet did not apply pin friction {physics.pin_lateral_friction} (got {got})")
        if physics.pin_friction_anchor:
            p.changeDynamics(grip, link, frictionAnchor=1, physicsClientId=c)
    p.setJointMotorControl2(
        grip, lift, p.POSITION_CONTROL, targetPosition=0.0, force=spec.lift_force_n,
        physicsClientId=c,
    )
    for j in drives:
        p.setJointMotorControl2(
            grip, j, p.POSITION_CONTROL, targetPosition=0.0, force=drive_force_n,
            maxVelocity=spec.pin_velocity_mps, physicsClientId=c,
        )
    return Scene(
        client=c, plane=plane, obj=obj, gripper=grip, spec=spec, lift_joint=lift,
        drive_joints=drives, slot_drive=slot_drive, link_slot=link_slot, faces_palm=faces,
        signs=signs, object_inertial=inertial, start_object_z=float(position[2]),
        drive_force_n=drive_force_n,
    )


def object_pose(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The object's URDF link frame in the world: position (3,), quaternion (4,) xyzw."""
    p = import_pybullet()
    c = scene.client
    com_pos, com_orn = p.getBasePositionAndOrientation(scene.obj, physicsClientId=c)
    ipos, iorn = p.invertTransform(*scene.object_inertial)
    pos, orn = p.multiplyTransforms(com_pos, com_orn, ipos, iorn)
    return np.asarray(pos, dtype=np.float64), np.asarray(orn, dtype=np.float64)


def object_com(scene: Scene) -> np.ndarray:
    """The object's centre of mass in the world, (3,) float64."""
    p = import_pybullet()
    return np.asarray(p.getBasePositionAndOrientation(scene.obj, physicsClientId=scene.client)[0])


def palm_pose(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The palm frame (centre of the finger area) in the world: position (3,), quaternion (4,)."""
    p = import_pybullet()
    st = p.getLinkState(scene.gripper, scene.lift_joint, computeForwardKinematics=1,
                        physicsClientId=scene.client)
    return np.asarray(st[4], dtype=np.float64), np.asarray(st[5], dtype=np.float64)


def drive_positions(scene: Scene) -> np.ndarray:
    """(len(drive_joints),) float64: current positions of the pin or jaw joints, metres."""
    p = import_pybullet()
    st = p.getJointStates(scene.gripper, scene.drive_joints, physicsClientId=scene.client)
    return np.asarray([s[0] for s in st], dtype=np.float64)


def slot_extensions(scene: Scene) -> np.ndarray:
    """(n_pins,) float64: each pin slot's extension (a jaw's for every slot of its finger)."""
    return drive_positions(scene)[scene.slot_drive]


def lift_position(scene: Scene) -> float:
    p = import_pybullet()
    return float(p.getJointState(scene.gripper, scene.lift_joint, physicsClientId=scene.client)[0])


def set_drive_targets(scene: Scene, targets: np.ndarray) -> None:
    """Command the pin (or jaw) drives to ``targets`` (len(drive_joints),) metres."""
    p = import_pybullet()
    # Per-joint calls: setJointMotorControlArray cannot set the speed cap (maxVelocity).
    for j, t in zip(scene.drive_joints, targets):
        p.setJointMotorControl2(
            scene.gripper, j, p.POSITION_CONTROL, targetPosition=float(t),
            force=scene.drive_force_n, maxVelocity=scene.spec.pin_velocity_mps,
            physicsClientId=scene.client,
        )


def set_lift_target(scene: Scene, z: float) -> None:
    p = import_pybullet()
    p.setJointMotorControl2(
        scene.gripper, scene.lift_joint, p.POSITION_CONTROL, targetPosition=float(z),
        force=scene.spec.lift_force_n, physicsClientId=scene.client,
    )


def contacts(scene: Scene) -> list[dict[str, Any]]:
    """Object-gripper contacts now.

    Each: ``pin`` (slot, or -1 for palm/finger/jaw), ``position`` (3,) on the object,
    ``normal`` (3,) unit, from the gripper INTO the object, ``force`` (N, normal force),
    ``distance`` (m, negative = penetration).
    """
    p = import_pybullet()
    out = []
    for cp in p.getContactPoints(bodyA=scene.obj, bodyB=scene.gripper, physicsClientId=scene.client):
        out.append({
            "pin": scene.link_slot.get(cp[4], -1),
            "position": np.asarray(cp[5], dtype=np.float64),
            # contactNormalOnB points from B (gripper) towards A (object): into the object.
            "normal": np.asarray(cp[7], dtype=np.float64),
            "force": float(cp[9]),
            "distance": float(cp[8]),
        })
    return out


def deepest_penetration(scene: Scene) -> float:
    """Deepest object-gripper penetration now, metres (0 when none)."""
    p = import_pybullet()
    deepest = 0.0
    for cp in p.getContactPoints(bodyA=scene.obj, bodyB=scene.gripper, physicsClientId=scene.client):
        if -cp[8] > deepest:
            deepest = -cp[8]
    return deepest


def object_gripper_touching(scene: Scene) -> bool:
    p = import_pybullet()
    return bool(p.getContactPoints(bodyA=scene.obj, bodyB=scene.gripper, physicsClientId=scene.client))


def reach_gap(scene: Scene) -> float:
    """How far the gripper's lowest point is above the highest point the object could still
    reach, metres (negative: it could reach the gripper).

    The object lies inside its axis-aligned box, so no point of it is farther from its centre
    of mass than the box's farthest corner, ``r``, in any future orientation. With only gravity,
    the ground and friction acting on it, its centre of mass rises at most its kinetic energy
    (translation and rotation, the rotation bounded by the largest principal inertia) over
    ``m g``. So no point of it can rise above ``z_com + r + E / (m g)``. Boxes come from
    ``getAABB``, which pads by the contact threshold: the object's is larger and the
    gripper's lower than the true geometry, both on the safe side. An articulated object
    (links) gets -inf: the bound does not hold for it.
    """
    p = import_pybullet()
    c = scene.client
    if p.getNumJoints(scene.obj, physicsClientId=c) > 0:
        return -math.inf
    lo, hi = (np.asarray(x, dtype=np.float64) for x in p.getAABB(scene.obj, -1, physicsClientId=c))
    com = np.asarray(p.getBasePositionAndOrientation(scene.obj, physicsClientId=c)[0], dtype=np.float64)
    r = float(np.linalg.norm(np.maximum(np.abs(hi - com), np.abs(lo - com))))
    v, w = (np.asarray(x, dtype=np.float64) for x in p.getBaseVelocity(scene.obj, physicsClientId=c))
    info = p.getDynamicsInfo(scene.obj, -1, physicsClientId=c)
    m, inertia = float(info[0]), max(float(x) for x in info[2])
    if m <= 0:
        return -math.inf
    energy = 0.5 * m * float(v @ v) + 0.5 * inertia * float(w @ w)
    reach = float(com[2]) + r + energy / (m * 9.81)
    # Links 0.. are the palm (fingers) and the pins or jaws; the fixed mount (-1) has no
    # collision shape, and its box would pin the bottom at the start height. The links' boxes
    # follow their world transforms, which a step leaves as they were before it moved the
    # joints and which forward kinematics (``palm_pose``, so every ``snapshot()``) brings up to
    # date: without it here, the exit's tick would depend on whether something had looked
    # since the last step (a log's /motion ticks, a replay's every tick), and a replay of a
    # logged episode would stop at another tick than the run it replays.
    p.getLinkState(scene.gripper, scene.lift_joint, computeForwardKinematics=1, physicsClientId=c)
    bottom = min(p.getAABB(scene.gripper, link, physicsClientId=c)[0][2]
                 for link in range(p.getNumJoints(scene.gripper, physicsClientId=c)))
    return float(bottom) - reach

