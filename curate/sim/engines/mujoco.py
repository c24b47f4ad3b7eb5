"""The MuJoCo engine: the bench's scene as MJCF (curate.sim.mjcf), stepped by ``mj_step``.

One compiled model per (object, gripper, settings), cached; each episode gets fresh
``MjData``, so episodes are independent and deterministic. Settings were chosen by measurement
(docs/sim2sim.md, "MuJoCo settings").

How the PyBullet drive maps here: PyBullet's POSITION_CONTROL moves a joint at most
``maxVelocity`` towards its target, pushing with at most ``force``. Here every drive is a stiff
``position`` actuator clipped to the drive force, and its setpoint walks towards the target at
the speed cap, kept within ``setpoint_lead_m`` of the joint, so a pin stopped by the object
presses with the full force and a retracting pin moves at once.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from curate.errors import CurateError
from curate.sim import mjcf

_MODEL_CACHE = 8


@dataclass(frozen=True)
class MujocoConfig:
    """MuJoCo solver and contact settings (docs/sim2sim.md gives the measurements)."""

    integrator: str = "implicitfast"
    """Integrator: implicitfast treats the actuators' damping implicitly (stable stiff drives)."""
    solver: str = "Newton"
    """Constraint solver: Newton | CG | PGS."""
    cone: str = "elliptic"
    """Friction cone: elliptic (the true Coulomb cone) or pyramidal."""
    impratio: float = 10.0
    """Frictional-to-normal impedance ratio; above 1 makes friction stiffer (less slip)."""
    iterations: int = 100
    """Largest number of solver iterations per step (Newton stops early on convergence)."""
    noslip_iterations: int = 0
    """Post-solve no-slip iterations (0 = off)."""
    condim: int = 3
    """Object contact dimensionality: 3 sliding, 4 + torsional, 6 + rolling."""
    multiccd: bool = False
    """Multiple contact points for convex-convex contacts (flat jaw on flat hull faces)."""
    solref: tuple[float, float] = (0.005, 1.0)
    """Contact solref (time constant s, damping ratio) of object contacts. MuJoCo's default
    0.02 s lets 0.5 N pins and 8 N jaws sink 2-7 mm into 50 g objects (measured); keep the
    time constant at least twice the time step."""
    solimp: tuple[float, float, float] = (0.9, 0.95, 0.001)
    """Contact solimp (dmin, dmax, width m) of object contacts; MuJoCo's default."""
    drive_stiffness_m: float = 0.0005
    """A drive reaches its full force this far short of its setpoint (kp = force / this)."""
    setpoint_lead_m: float = 0.002
    """Largest distance a drive's setpoint may run ahead of (or behind) the joint."""
    lift_kp: float = 2.0e4
    """Lift actuator gain, N/m (gravity-compensated gripper: it only carries the object)."""

    def validate(self) -> None:
        if self.integrator not in ("Euler", "implicit", "implicitfast", "RK4"):
            raise CurateError(f"mujoco integrator {self.integrator!r} is not one of Euler, implicit, implicitfast, RK4")
        if self.solver not in ("Newton", "CG", "PGS"):
            raise CurateError(f"mujoco solver {self.solver!r} is not one of Newton, CG, PGS")
        if self.cone not in ("elliptic", "pyramidal"):
            raise CurateError(f"mujoco cone must be elliptic or pyramidal, not {self.cone!r}")
        if self.condim not in (1, 3, 4, 6):
            raise CurateError(f"mujoco condim must be 1, 3, 4 or 6, not {self.condim}")
        if self.impratio < 1 or self.iterations < 1 or self.drive_stiffness_m <= 0:
            raise CurateError("mujoco impratio must be >= 1, iterations >= 1, drive_stiffness_m > 0")

    def option_xml(self, timestep: float) -> str:
        """The ``<option>`` line of a scene run with these settings at ``timestep`` seconds:
        the bench's, and ``scene.xml``'s of ``curate export mjcf``."""
        flags = '<flag multiccd="enable"/>' if self.multiccd else ""
        return (f'  <option timestep="{mjcf._f(timestep)}" gravity="0 0 -9.81" '
                f'integrator="{self.integrator}" solver="{self.solver}" cone="{self.cone}" '
                f'impratio="{mjcf._f(self.impratio)}" iterations="{self.iterations}" '
                f'noslip_iterations="{self.noslip_iterations}">{flags}</option>\n')

    def contact_params(self) -> str:
        """The ``solref`` and ``solimp`` attributes of the object's contacts."""
        return f'solref="{mjcf._v(*self.solref)}" solimp="{mjcf._v(*self.solimp)}"'


def scene_xml(entry: dict[str, Any], hull_files: list[str], spec: Any, physics: Any,
              drive_force_n: float, cfg: MujocoConfig) -> str:
    """MJCF text of one bench scene: a plane, the object (frame at the origin; its pose is set
    through the free joint), the gripper over ``physics.grasp_xy``.

    Friction follows PyBullet's rules (curate.sim.mjcf.combined_friction): the object's
    geoms carry its contact with the pins; the object-ground contact is an explicit ``<pair>``
    per hull with its own product, and the plane collides with nothing else (the gripper
    never reaches the ground: it starts ``ground_clearance_m`` above it and only rises).
    """
    pin_roll = getattr(physics, "pin_rolling_friction", 0.0)
    pin_spin = getattr(physics, "pin_spinning_friction", 0.0)
    pins = mjcf.combined_friction(physics.object_lateral_friction, physics.pin_lateral_friction,
                                  physics.object_rolling_friction, pin_roll, 0.0, pin_spin)
    ground = mjcf.combined_friction(physics.object_lateral_friction, physics.ground_lateral_friction,
                                    physics.object_rolling_friction, 0.0)
    # Rolling and spinning friction given to the gripper itself (Fit2Form's fingers) are
    # simulated: those contacts get all six dimensions whatever cfg.condim says.
    condim = 6 if (pin_roll > 0 or pin_spin > 0) else cfg.condim
    contact = mjcf.ContactSettings(sliding=pins[0], torsional=pins[1], rolling=pins[2], condim=condim)
    sr = cfg.contact_params()
    base = (physics.grasp_xy[0], physics.grasp_xy[1], spec.center_height_m)
    body = mjcf.object_body_xml("object", entry, len(hull_files), (0, 0, 0), (0, 0, 0, 1), contact,
                                visual=False, contact_params=sr)
    g = ground
    pairs = "".join(
        f'    <pair geom1="floor" geom2="object_hull_{i}" condim="{cfg.condim}" '
        f'friction="{mjcf._v(g[0], g[0], g[1], g[2], g[2])}" {sr}/>\n' for i in range(len(hull_files)))
    return (
        '<mujoco model="curate-bench">\n'
        '  <compiler angle="radian" autolimits="true"/>\n'
        + cfg.option_xml(1.0 / physics.physics_hz)
        + "  <asset>\n" + mjcf.object_assets_xml("object", hull_files, None) + mjcf.gripper_assets_xml(spec)
        + "  </asset>\n"
        "  <worldbody>\n"
        '    <geom name="floor" type="plane" size="0 0 1" contype="0" conaffinity="0"/>\n'
        + body + mjcf.gripper_body_xml(spec, base)
        + "  </worldbody>\n  <contact>\n" + pairs + "  </contact>\n"
        "  <actuator>\n"
        + mjcf.gripper_actuators_xml(spec, drive_force_n, cfg.drive_stiffness_m, cfg.lift_kp)
        + "  </actuator>\n</mujoco>\n")


def hull_paths(entry: dict[str, Any], manifest_path: Path) -> list[str]:
    """Absolute paths of the object's collision hulls (the manifest's ``collision`` list)."""
    from curate.manifest import resolve_path

    files = entry.get("collision") or []
    if not files:
        raise CurateError(f"{manifest_path}: object {entry.get('id')} lists no collision hulls")
    out = []
    for f in files:
        p = resolve_path(manifest_path, f)
        if not Path(p).is_file():
            raise CurateError(f"{p}: collision hull of {entry.get('id')} not found")
        out.append(str(p))
    return out


def compile_model(xml: str, where: str) -> Any:
    import mujoco

    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as e:
        raise CurateError(f"{where}: MuJoCo cannot compile the scene ({e})") from e


class MujocoEngine:
    """The bench scene in MuJoCo (see the module docstring)."""

    name = "mujoco"

    def __init__(self, cfg: MujocoConfig | None = None) -> None:
        self.cfg = cfg or MujocoConfig()
        self.cfg.validate()
        self._models: OrderedDict[tuple, Any] = OrderedDict()
        self.model: Any = None
        self.data: Any = None
        self._renderer: Any = None
        self._renderer_key: tuple | None = None

    # -- building ----------------------------------------------------------------------------
    def load(self, entry: dict[str, Any], manifest_path: Path, spec: Any, physics: Any,
             position: np.ndarray, quaternion: np.ndarray, drive_force_n: float) -> None:
        import mujoco

        hulls = hull_paths(entry, manifest_path)
        key = (entry.get("id"), tuple(hulls), spec, float(drive_force_n), repr(asdict(physics)),
               repr(asdict(self.cfg)),
               repr((entry.get("mass_kg"), entry.get("com"), entry.get("inertia"))))
        m = self._models.get(key)
        if m is None:
            xml = scene_xml(entry, hulls, spec, physics, drive_force_n, self.cfg)
            m = compile_model(xml, f"{manifest_path}: object {entry.get('id')}")
            self._models[key] = m
            while len(self._models) > _MODEL_CACHE:
                self._models.popitem(last=False)
        else:
            self._models.move_to_end(key)
        self.model = m
        self.data = mujoco.MjData(m)
        self._index(spec)
        q = np.asarray(quaternion, dtype=np.float64)
        self.data.qpos[self._obj_q:self._obj_q + 3] = position
        self.data.qpos[self._obj_q + 3:self._obj_q + 7] = mjcf.quat_wxyz(q / np.linalg.norm(q))
        self._targets = np.zeros(self.n_drives)
        self._setpoints = np.zeros(self.n_drives)
        self._speed_step = spec.pin_velocity_mps * m.opt.timestep
        mujoco.mj_forward(m, self.data)

    def _index(self, spec: Any) -> None:
        """Ids of the joints, actuators and geoms the queries need (same for every load)."""
        import mujoco

        m = self.model
        jid = mujoco.mj_name2id
        obj_body = jid(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._obj_body = obj_body
        self._obj_q = int(m.jnt_qposadr[jid(m, mujoco.mjtObj.mjOBJ_JOINT, "object_free")])
        self._lift_q = int(m.jnt_qposadr[jid(m, mujoco.mjtObj.mjOBJ_JOINT, "lift")])
        self._lift_act = jid(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "lift")
        names = mjcf.drive_joint_names(spec)
        self._drive_q = np.array([m.jnt_qposadr[jid(m, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in names])
        self._drive_act = np.array([jid(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names])
        faces, signs = mjcf.pin_layout(spec)
        self.faces_palm, self.signs = faces, signs
        self.n_drives = len(names)
        self.travel_m = spec.travel_m
        self._slot_drive = np.arange(len(signs)) if spec.kind == "pin" else np.where(signs > 0, 0, 1)
        self._base = np.array([*m.body_pos[jid(m, mujoco.mjtObj.mjOBJ_BODY, "mount")]])
        gb = m.geom_bodyid
        self._is_obj = gb == obj_body
        body_slot = np.full(m.nbody, -1)
        if spec.kind == "pin":
            for i in range(spec.n_pins):
                body_slot[jid(m, mujoco.mjtObj.mjOBJ_BODY, f"pin_{i}")] = i
        self._geom_slot = body_slot[gb]
        floor = jid(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._is_grip = ~self._is_obj
        self._is_grip[floor] = False
        self._ray_groups = np.zeros(6, dtype=np.uint8)
        self._ray_groups[mjcf.OBJECT_GROUP] = 1
        self._com_local = np.array(m.body_ipos[obj_body])

    # -- stepping ----------------------------------------------------------------------------
    def step(self) -> None:
        import mujoco

        d = self.data
        q = d.qpos[self._drive_q]
        lead = self.cfg.setpoint_lead_m
        sp = np.clip(self._setpoints, q - lead, q + lead)
        sp = sp + np.clip(self._targets - sp, -self._speed_step, self._speed_step)
        self._setpoints = sp
        d.ctrl[self._drive_act] = sp
        mujoco.mj_step(self.model, d)
        # Poses, rays and contacts are read between steps; keep the kinematics current.
        mujoco.mj_kinematics(self.model, d)

    def set_drive_targets(self, targets: np.ndarray) -> None:
        self._targets = np.clip(np.asarray(targets, dtype=np.float64), 0.0, self.travel_m)

    def set_lift_target(self, z: float) -> None:
        self.data.ctrl[self._lift_act] = float(z)

    # -- queries -----------------------------------------------------------------------------
    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        q = self.data.qpos[self._obj_q:self._obj_q + 7]
        w = q[3:7] / np.linalg.norm(q[3:7])
        return np.array(q[:3]), np.array([w[1], w[2], w[3], w[0]])

    def object_com(self) -> np.ndarray:
        return np.array(self.data.xipos[self._obj_body])

    def palm_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos = self._base.copy()
        pos[2] += self.data.qpos[self._lift_q]
        return pos, np.array([0.0, 0.0, 0.0, 1.0])

    def slot_extensions(self) -> np.ndarray:
        return np.array(self.data.qpos[self._drive_q])[self._slot_drive]

    def cast_rays(self, starts: np.ndarray, dirs: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
        import mujoco

        m, d = self.model, self.data
        hits = starts + dirs * length
        dist = np.full(len(starts), float(length))
        gid = np.zeros(1, dtype=np.int32)
        for i in range(len(starts)):
            vec = dirs[i] * length
            x = mujoco.mj_ray(m, d, starts[i], vec, self._ray_groups, 1, -1, gid)
            if 0.0 <= x <= 1.0 and gid[0] >= 0 and self._is_obj[gid[0]]:
                hits[i] = starts[i] + x * vec
                dist[i] = x * length
        return hits, dist

    def _object_gripper(self) -> np.ndarray:
        """Indices of the current contacts between the object and the gripper."""
        n = self.data.ncon
        if n == 0:
            return np.zeros(0, dtype=int)
        g = self.data.contact.geom[:n]
        a, b = g[:, 0], g[:, 1]
        sel = (self._is_obj[a] & self._is_grip[b]) | (self._is_obj[b] & self._is_grip[a])
        return np.nonzero(sel)[0]

    def contacts(self) -> list[dict[str, Any]]:
        import mujoco

        d = self.data
        out = []
        f6 = np.zeros(6)
        for i in self._object_gripper():
            c = d.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            n = np.array(c.frame[:3])  # from geom1 towards geom2
            dist = float(c.dist)
            if self._is_obj[g2]:
                into, grip = n, g1
                on_obj = c.pos + n * dist / 2
            else:
                into, grip = -n, g2
                on_obj = c.pos - n * dist / 2
            mujoco.mj_contactForce(self.model, d, int(i), f6)
            out.append({"pin": int(self._geom_slot[grip]), "position": np.array(on_obj),
                        "normal": np.array(into), "force": float(f6[0]), "distance": dist})
        return out

    def deepest_penetration(self) -> float:
        idx = self._object_gripper()
        if len(idx) == 0:
            return 0.0
        return max(0.0, float(-self.data.contact.dist[idx].min()))

    def touching(self) -> bool:
        return len(self._object_gripper()) > 0

    # -- camera ------------------------------------------------------------------------------
    def _renderer_for(self, width: int, height: int) -> Any:
        """An offscreen ``mujoco.Renderer`` for the loaded model, made once per model and size
        (its GL context holds the model's meshes)."""
        key = (id(self.model), width, height)
        if self._renderer is not None and self._renderer_key == key:
            return self._renderer
        self._close_renderer()
        import os

        import mujoco

        try:
            self._renderer = mujoco.Renderer(self.model, height, width)
        except Exception as e:  # each GL backend (glfw, EGL, OSMesa) fails with its own type
            gl = os.environ.get("MUJOCO_GL") or "unset"
            raise CurateError(
                f"MuJoCo cannot render the in-hand camera offscreen here ({type(e).__name__}: {e}). "
                f"It needs an OpenGL context: MUJOCO_GL is {gl}; set MUJOCO_GL=egl (a GPU, or Mesa's "
                "EGL on the CPU) or MUJOCO_GL=osmesa before Python first imports mujoco, or use "
                "engine='pybullet', whose TinyRenderer needs no GPU") from e
        self._renderer_key = key
        return self._renderer

    def _close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        self._renderer_key = None

    def render_camera(self, view: np.ndarray, proj: np.ndarray, width: int, height: int,
                      near: float, far: float) -> tuple[np.ndarray, np.ndarray]:
        """``mujoco.Renderer`` with its camera put where ``view`` says and its frustum taken
        from ``proj``: rgb (H, W, 3) uint8, z-depth (H, W) float32 metres. The object's
        collision hulls are what is drawn of it (the bench's scene has no visual mesh)."""
        import mujoco

        r = self._renderer_for(width, height)
        m = self.model
        eye = np.linalg.inv(np.asarray(view, dtype=np.float64))
        p = np.asarray(proj, dtype=np.float64)
        left, right = near * (p[0, 2] - 1) / p[0, 0], near * (p[0, 2] + 1) / p[0, 0]
        bottom, top = near * (p[1, 2] - 1) / p[1, 1], near * (p[1, 2] + 1) / p[1, 1]
        # MuJoCo sets the frustum's width from the image's aspect ratio: it has no fx != fy.
        if abs((right - left) * height - (top - bottom) * width) > 1e-6 * (right - left) * height:
            raise CurateError("MuJoCo's camera needs square pixels (fx == fy)")
        opt = mujoco.MjvOption()
        opt.geomgroup[:] = 1  # the object's hulls are in group 3, hidden by default
        cam = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(m, cam)
        # The Renderer turns its depth buffer into metres with the model's clip planes, so they
        # are set to the camera's for the call and put back after.
        saved = (float(m.vis.map.znear), float(m.vis.map.zfar))
        extent = float(m.stat.extent)
        try:
            m.vis.map.znear, m.vis.map.zfar = near / extent, far / extent
            r.update_scene(self.data, camera=cam, scene_option=opt)
            for c in r.scene.camera:
                c.pos[:] = eye[:3, 3]
                c.forward[:] = -eye[:3, 2]
                c.up[:] = eye[:3, 1]
                c.frustum_center = (left + right) / 2
                c.frustum_width = (right - left) / 2
                c.frustum_bottom, c.frustum_top = bottom, top
                c.frustum_near, c.frustum_far = near, far
                c.orthographic = 0
            r.disable_depth_rendering()
            rgb = np.array(r.render(), dtype=np.uint8)
            r.enable_depth_rendering()
            depth = np.array(r.render(), dtype=np.float32)
        finally:
            m.vis.map.znear, m.vis.map.zfar = saved
        return rgb, depth

    def close(self) -> None:
        self._close_renderer()
        self.model = None
        self.data = None
