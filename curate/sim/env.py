"""The pin-pression grasping environment (gymnasium id ``curate/PinPression-v0``).

One episode: a fresh world (PyBullet, or MuJoCo with ``engine="mujoco"``) with one manifest object at its resting pose and the
gripper above it, top-down, pins retracted. Each policy step sets the 32 pin targets and runs
``physics_hz / control_hz`` physics steps. Layout of the observation and action, the episode
logic and the reward units are in ``docs/observation.md``; physics choices in ``docs/physics.md``.
``observation="student"`` swaps the flat state observation for what the real gripper measures:
an in-hand RGB-D camera (curate.sim.camera) and the pin extensions; the state then comes in
``info["state"]``.

Episode logic, in short:

- stage ``ground``: the pins move to the step's targets with the object on the ground;
- chi1 > ``chi_threshold`` (after that step's adjustment) starts the lift. In ``gwl`` mode the
  episode goes on in stage ``air``: the gripper rises ``lift_speed_mps`` and the pins keep
  following the targets; in ``gtl`` mode the lift runs to the top at once with the pins held;
- chi2 > ``chi_threshold``, or the ``max_steps``-th step, ends the episode: the lift is finished
  (or made, if it never started) with the pins held at their last targets, the gripper holds
  ``hold_s`` at ``lift_height_m``, and success is judged.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from curate.bullet import import_pybullet
from curate.errors import CurateError
from curate.sim import scene as sc
from curate.sim.camera import CameraSettings, InHandCamera, noise_seed
from curate.sim.encoder import FEATURE_DIM, get_encoder, load_pointcloud, object_feature
from curate.sim.engines import ENGINES, Engine, make_engine
from curate.sim.features import BASE_SIZE, per_pin_size, pin_features, to_frame
from curate.sim.gripper import GripperSpec

STAGES = ("ground", "air", "done")
EXIT_CHECK_EVERY = 6
"""Physics steps between early-exit checks (40 Hz at 240 Hz)."""
EXIT_MARGIN_M = 0.01
"""Clearance the early exit wants between the gripper and the object's reach."""
MUJOCO_HZ = 480
"""MuJoCo's physics rate for both grippers (measured, docs/sim2sim.md)."""
MODES = ("gwl", "gtl", "chi1_0", "chi1_1")
SUCCESS_RULES = ("lift", "touching")
FORCE_MODES = ("per_pin", "total")
OBSERVATIONS = ("state", "student")
FINGERS = ("", "imprint")


@dataclass
class EnvConfig:
    """Settings of :class:`PinPressionEnv`. Defaults follow the paper where it is explicit and
    the measurements of ``docs/physics.md`` where it is not."""

    grid: int = 4
    """Pins per finger side: 3, 4 or 5 (grid x grid pins per finger, same finger area)."""
    gripper: str = "pin"
    """``"pin"`` (pin-pression) or ``"wsg50"`` (flat parallel jaw, the baseline)."""
    mode: str = "gwl"
    """``"gwl"`` grasp-while-lift allowed | ``"gtl"`` grasp-then-lift only | ``"chi1_0"`` chi1
    forced to 0 (lift only at the end) | ``"chi1_1"`` chi1 forced to 1 at step 0."""
    max_steps: int = 11
    """C: policy steps per episode at most (paper: 11)."""
    force_n: float = 0.5
    """Grasp force, newtons (paper: 0.5 N); how it is shared is ``force_mode``."""
    force_mode: str = "per_pin"
    """``"per_pin"``: every pin drive pushes with ``force_n``; ``"total"``: each finger pushes
    with ``force_n`` in all, shared by its pins. A WSG50 jaw gets one pin finger's total."""
    object_lateral_friction: float = 0.2
    """Object's lateral friction (paper: 0.2)."""
    object_rolling_friction: float = 0.001
    """Object's rolling friction (paper: 0.001)."""
    pin_lateral_friction: float = 1.0
    """Lateral friction of the pins, fingers and jaws. PyBullet multiplies it with the object's,
    so 1.0 makes the contact's coefficient the paper's 0.2."""
    pin_rolling_friction: float = 0.0
    """Rolling friction of the pins, fingers and jaws (0: the paper's bench). PyBullet combines
    it as ``r_gripper * mu_object + r_object * mu_gripper``; Fit2Form's fingers use 1."""
    pin_spinning_friction: float = 0.0
    """Spinning (torsional) friction of the pins, fingers and jaws, combined as rolling is
    (0: the paper's bench; Fit2Form's fingers use 1)."""
    pin_friction_anchor: bool = False
    """PyBullet's friction anchor on the pins, fingers and jaws (``changeDynamics(...,
    frictionAnchor=1)``): contact points keep their anchor while they stick instead of
    drifting. Off on the bench; one of the readings of ``bench/calibrate.py``. PyBullet only."""
    ground_clearance_m: float = 0.002
    """Height of the finger area's bottom edge (and of the lowest pin tips' bottoms) above the
    ground at the start pose (``GripperSpec.ground_clearance_m``)."""
    success_rule: str = "lift"
    """How success is judged after the hold. ``"lift"`` (the bench): the object rose at least
    ``lift_height_m - success_drop_m``, still touches the gripper, and never sank past
    ``max_penetration_m``. ``"touching"``: Fit2Form's ``check_grasp``, the object still touches
    the gripper, nothing else (docs/physics.md, "Calibration")."""
    yaw_range_deg: float = 0.0
    """Random object rotation about z at reset, uniform in +-range degrees (rotation sweeps)."""
    yaw_offset_deg: float = 0.0
    """A fixed rotation about z added to the seeded yaw at reset, degrees: the robustness
    offsets of a table (``curate eval --sweep yaw-offset``). An explicit ``yaw_deg`` reset
    option (replays, the expert's units) is taken as it is."""
    lift_height_m: float = 0.30
    """How high the gripper lifts to test the grasp (paper: 30 cm)."""
    hold_s: float = 1.0
    """Time the gripper holds still at the top before success is judged."""
    lift_speed_mps: float = 0.15
    """Lift speed; in GwL an air step raises the gripper lift_speed / control_hz."""
    success_drop_m: float = 0.05
    """Success needs the object to have risen at least lift_height_m - success_drop_m."""
    max_penetration_m: float = 0.005
    """A grasp whose deepest object-gripper penetration exceeds this is not a success."""
    physics_hz: int = 0
    """Physics steps per second; 0 picks by gripper: 240 for the pins, 480 for the WSG50, whose
    8 N box jaws sink through mesh hulls at 240 Hz (docs/physics.md)."""
    solver_iterations: int = 50
    """Constraint solver iterations per physics step (measured, docs/physics.md)."""
    control_hz: int = 4
    """Policy steps per simulated second (physics_hz must be a multiple)."""
    settle_s: float = 0.1
    """Simulated time the object settles at reset before the first observation."""
    chi_threshold: float = 0.5
    """chi1 / chi2 fire when the action value is above this."""
    encoder: str = "geometric"
    """Object feature: ``"geometric"`` (fixed descriptor), a ``.npz`` of precomputed features,
    or ``"module:attr"`` naming an Encoder."""
    feature_cache: str = ""
    """Folder of the object-feature cache ('' = $CURATE_CACHE_DIR/features or ~/.cache/curate)."""
    q1_alpha: float | None = None
    """Distance weight alpha (1/m) of the generalized Q1; None uses curate.sim.q1's default."""
    engine: str = "pybullet"
    """Physics engine: ``"pybullet"`` or ``"mujoco"`` (docs/sim2sim.md)."""
    mujoco_cone: str = "elliptic"
    """MuJoCo only: friction cone, ``"elliptic"`` or ``"pyramidal"`` (docs/sim2sim.md)."""
    mujoco_impratio: float = 10.0
    """MuJoCo only: frictional-to-normal impedance ratio (docs/sim2sim.md)."""
    mujoco_condim: int = 3
    """MuJoCo only: object contact dimensions, 3 (sliding), 4 (+ torsional) or 6 (+ rolling)."""
    early_exit: bool = True
    """Stop simulating the lift and hold once the episode is a certain failure: the object is
    out of the gripper's reach for good (docs/physics.md, "Early exit"). The outcome, Q1, the
    times, the penetration and the pins' final extensions reported are those of the full
    lift. False simulates every step (the exact mode). PyBullet only; MuJoCo runs exact."""
    observation: str = "state"
    """``"state"``: the flat teacher observation (docs/observation.md). ``"student"``: a Dict of
    what the real gripper can measure, the in-hand camera's ``depth`` and ``rgb``, the ``pins``'
    extensions and the ``stage`` and ``step`` one-hots; the state observation then comes in
    ``info["state"]`` (docs/observation.md, "Student observation")."""
    camera_width: int = 96
    """In-hand camera image width, pixels (the D405's 87 deg side, along the finger axis)."""
    camera_height: int = 56
    """In-hand camera image height, pixels; 96 x 56 keeps the D405's 87 x 58 deg with square
    pixels."""
    camera_vfov_deg: float = 58.0
    """In-hand camera vertical field of view (D405 depth: 58 deg); the horizontal one follows
    from the aspect ratio (87 deg at 96 x 56)."""
    camera_standoff_m: float = 0.02
    """The camera's optical centre this far above the palm's underside, behind an opening in the
    palm, so that a 5.5 cm object standing under the palm is 4.2 cm away, past the D405's Min-Z."""
    camera_min_depth_m: float = 0.04
    """Nearer depths read 0 (invalid): the D405's Min-Z at 424 x 240, its smallest mode."""
    camera_max_depth_m: float = 0.50
    """Farther depths read 0 (invalid): the far end of the D405's ideal range (7-50 cm)."""
    camera_depth_noise: float = 0.0
    """Stereo depth noise as the RMS disparity error, pixels: std = z^2 * this / (f * b), with the
    D405's focal length at 424 px wide and its 18 mm baseline. 0 = off; Intel's typical 0.08
    gives 0.2 mm at 10 cm, 1.8 mm at 30 cm."""
    camera_depth_dropout: float = 0.0
    """Share of depth pixels set to 0 (invalid), independently per pixel and frame; 0 = off."""
    camera_depth_unit_m: float = 0.0
    """Depth quantisation step, metres (the z16 depth unit: the D405's 0.0001, or 0.001 as other
    D400s); 0 = off."""
    camera_jitter_m: float = 0.0
    """Camera mount error: per-episode Gaussian translation, std per axis, metres; 0 = off."""
    camera_jitter_deg: float = 0.0
    """Camera mount error: per-episode Gaussian rotation vector, std per axis, degrees; 0 = off."""
    pin_noise_m: float = 0.0
    """Gaussian noise, std in metres, on the pin extensions of the student observation (the
    readings clipped to the travel); 0 = off. The state observation never has noise."""
    fingers: str = ""
    """The WSG50's fingers: ``""`` the flat WSG-FMF pads; ``"imprint"`` each object's imprint
    pair from the manifest's store, built by ``curate fingers imprint`` at ``imprint_yaw_deg``
    and ``imprint_clearance_mm`` (docs/fingers.md). Needs ``gripper="wsg50"``."""
    imprint_yaw_deg: float = 0.0
    """With ``fingers="imprint"``: the design yaw of the pairs to load, degrees (the object's
    own yaw at reset is still ``yaw_range_deg``'s draw)."""
    imprint_clearance_mm: float = 1.0
    """With ``fingers="imprint"``: the design clearance of the pairs to load, mm."""

    def validate(self) -> None:
        if self.grid not in (3, 4, 5):
            raise CurateError(f"grid must be 3, 4 or 5, not {self.grid}")
        if self.gripper not in ("pin", "wsg50"):
            raise CurateError(f"gripper must be 'pin' or 'wsg50', not {self.gripper!r}")
        if self.mode not in MODES:
            raise CurateError(f"mode must be one of {MODES}, not {self.mode!r}")
        if self.force_mode not in FORCE_MODES:
            raise CurateError(f"force_mode must be one of {FORCE_MODES}, not {self.force_mode!r}")
        if self.max_steps < 1 or self.force_n <= 0 or self.lift_height_m <= 0:
            raise CurateError("max_steps, force_n and lift_height_m must be positive")
        if self.engine not in ENGINES:
            raise CurateError(f"engine must be one of {ENGINES}, not {self.engine!r}")
        if self.physics_hz < 0 or self.control_hz <= 0 or self.resolved_physics_hz() % self.control_hz:
            raise CurateError(f"physics_hz {self.resolved_physics_hz()} must be a multiple of control_hz {self.control_hz}")
        if self.observation not in OBSERVATIONS:
            raise CurateError(f"observation must be one of {OBSERVATIONS}, not {self.observation!r}")
        if self.success_rule not in SUCCESS_RULES:
            raise CurateError(f"success_rule must be one of {SUCCESS_RULES}, not {self.success_rule!r}")
        if self.ground_clearance_m < 0:
            raise CurateError(f"ground_clearance_m must be >= 0, not {self.ground_clearance_m}")
        if self.pin_noise_m < 0:
            raise CurateError(f"pin_noise_m must be >= 0, not {self.pin_noise_m}")
        if self.fingers not in FINGERS:
            raise CurateError(f"fingers must be one of {FINGERS}, not {self.fingers!r}")
        if self.fingers and self.gripper != "wsg50":
            raise CurateError(f"fingers={self.fingers!r} replaces the WSG50's pads: it needs gripper='wsg50'")
        self.camera_settings().validate()

    def camera_settings(self) -> CameraSettings:
        """The in-hand camera's settings (curate.sim.camera) from the ``camera_*`` fields."""
        return CameraSettings(
            width=self.camera_width, height=self.camera_height, vfov_deg=self.camera_vfov_deg,
            standoff_m=self.camera_standoff_m, min_depth_m=self.camera_min_depth_m,
            max_depth_m=self.camera_max_depth_m, depth_noise_subpixel=self.camera_depth_noise,
            depth_dropout=self.camera_depth_dropout, depth_unit_m=self.camera_depth_unit_m,
            jitter_m=self.camera_jitter_m, jitter_deg=self.camera_jitter_deg)

    def resolved_physics_hz(self) -> int:
        """``physics_hz``, or the engine's and gripper's measured default when it is 0."""
        if self.physics_hz:
            return self.physics_hz
        if self.engine == "mujoco":
            return MUJOCO_HZ
        return 240 if self.gripper == "pin" else 480

    def mujoco_settings(self) -> dict[str, Any]:
        """The ``MujocoConfig`` fields this config sets (curate.sim.engines.mujoco)."""
        return {"cone": self.mujoco_cone, "impratio": self.mujoco_impratio, "condim": self.mujoco_condim}

    def drive_force(self) -> float:
        """Force of one drive: a pin, or a WSG50 jaw."""
        per_finger = self.grid * self.grid
        if self.gripper == "pin":
            return self.force_n if self.force_mode == "per_pin" else self.force_n / per_finger
        return self.force_n * per_finger if self.force_mode == "per_pin" else self.force_n

    def gripper_spec(self) -> GripperSpec:
        return GripperSpec(kind=self.gripper, grid=self.grid, pin_force_n=self.drive_force(),
                           ground_clearance_m=self.ground_clearance_m)


def observation_size(grid: int = 4, max_steps: int = 11) -> int:
    """Length of the flat observation: 519 + 14 + 3 + C + n_pins (15 + n_pins) (2051 for 4x4)."""
    n = 2 * grid * grid
    return 3 + 4 + FEATURE_DIM + 14 + len(STAGES) + max_steps + n * per_pin_size(n)


def grid_from_observation_size(size: int, max_steps: int = 11) -> int:
    """The grid whose observation has ``size`` values (CurateError if none does)."""
    for g in (3, 4, 5):
        if observation_size(g, max_steps) == size:
            return g
    raise CurateError(f"no pin grid gives an observation of {size} values (C = {max_steps})")


def split_observation(obs: np.ndarray, grid: int = 4, max_steps: int = 11) -> dict[str, np.ndarray]:
    """Name the parts of a flat observation (or a batch ``(..., size)``).

    Keys: ``object_position`` (3), ``object_quaternion`` (4, xyzw), ``object_feature`` (512),
    ``gripper_position`` (3, world), ``gripper_quaternion`` (4, world),
    ``gripper_position_object`` (3), ``gripper_quaternion_object`` (4), ``stage`` (3),
    ``step`` (C), ``pins`` (n_pins, 15 + n_pins) and its columns ``pin_tip_world``,
    ``pin_tip_object``, ``pin_hit_world``, ``pin_hit_object`` (n_pins, 3 each),
    ``pin_distance``, ``pin_extension``, ``pin_sign`` (n_pins,), ``pin_onehot`` (n_pins, n_pins).
    """
    obs = np.asarray(obs)
    size = observation_size(grid, max_steps)
    if obs.shape[-1] != size:
        raise CurateError(f"observation has {obs.shape[-1]} values; grid {grid}, C {max_steps} needs {size}")
    n = 2 * grid * grid
    cuts = [("object_position", 3), ("object_quaternion", 4), ("object_feature", FEATURE_DIM),
            ("gripper_position", 3), ("gripper_quaternion", 4), ("gripper_position_object", 3),
            ("gripper_quaternion_object", 4), ("stage", len(STAGES)), ("step", max_steps)]
    out: dict[str, np.ndarray] = {}
    i = 0
    for name, k in cuts:
        out[name] = obs[..., i:i + k]
        i += k
    pins = obs[..., i:].reshape(obs.shape[:-1] + (n, per_pin_size(n)))
    out["pins"] = pins
    out["pin_tip_world"] = pins[..., 0:3]
    out["pin_tip_object"] = pins[..., 3:6]
    out["pin_hit_world"] = pins[..., 6:9]
    out["pin_hit_object"] = pins[..., 9:12]
    out["pin_distance"] = pins[..., 12]
    out["pin_extension"] = pins[..., 13]
    out["pin_sign"] = pins[..., 14]
    out["pin_onehot"] = pins[..., BASE_SIZE:]
    return out


HOLDOUT_TENTHS = 1
"""``SPLIT/val`` holds this many tenths of ``SPLIT``'s objects (by a hash of each id)."""


def in_holdout(object_id: str) -> bool:
    """Whether an object falls in the held-out slice of its split (``SPLIT/val``): a fixed
    tenth of the ids, by a seeded hash of the id alone, so the slice does not move when other
    objects are added or removed."""
    from curate.seeding import derive_seed

    return derive_seed(0, "holdout-slice", object_id) % 10 < HOLDOUT_TENTHS


def select_objects(manifest: dict[str, Any], split: str, where: str) -> list[dict[str, Any]]:
    """Entries of ``split``, sorted by id:

    - ``all``, ``tag:NAME``, or a split name (``train``, ``test``, ``unseen:pybullet``, ...);
    - ``SPLIT/val`` and ``SPLIT/fit``: the held-out tenth of ``SPLIT`` (:func:`in_holdout`) and
      the rest, for validating learners fitted on ``SPLIT/fit``;
    - ``A+B``: the union of splits, each in the forms above (``unseen:pybullet+train/val``).
    """
    if "+" in split:
        seen: dict[str, dict[str, Any]] = {}
        for part in split.split("+"):
            for o in select_objects(manifest, part, where):
                seen.setdefault(o["id"], o)
        return sorted(seen.values(), key=lambda o: o["id"])
    if split.endswith(("/val", "/fit")):
        base, _, side = split.rpartition("/")
        chosen = [o for o in select_objects(manifest, base, where) if in_holdout(o["id"]) == (side == "val")]
        if not chosen:
            raise CurateError(f"{where}: no objects in split {split!r}")
        return chosen
    objs = manifest.get("objects") or []
    if split == "all":
        chosen = list(objs)
    elif split.startswith("tag:"):
        tag = split[4:]
        chosen = [o for o in objs if tag in (o.get("tags") or [])]
    else:
        chosen = [o for o in objs if o.get("split") == split]
    if not chosen:
        raise CurateError(f"{where}: no objects in split {split!r}")
    return sorted(chosen, key=lambda o: o["id"])


def _quat_in_frame(q: np.ndarray, frame_q: np.ndarray) -> np.ndarray:
    p = import_pybullet()
    inv = p.invertTransform((0, 0, 0), frame_q.tolist())[1]
    return np.asarray(p.multiplyTransforms((0, 0, 0), inv, (0, 0, 0), q.tolist())[1])


class PinPressionEnv(gymnasium.Env):
    """Grasping one manifest object with the pin-pression gripper (or the WSG50 baseline).

    Args:
        manifest: path of a built manifest (docs/manifest.md).
        split: ``train`` | ``test`` | ``tag:chal-h`` | ``tag:chal-t`` | ``all`` | a split name.
        config: EnvConfig; ``overrides`` replace its fields (e.g. ``mode="gtl"``).
    """

    metadata = {"render_modes": []}

    def __init__(self, manifest: str | Path, split: str = "all", config: EnvConfig | None = None,
                 **overrides: Any):
        from curate.manifest import load_manifest

        cfg = dataclasses.replace(config or EnvConfig(), **overrides) if overrides else (config or EnvConfig())
        cfg.validate()
        # Store the concrete rate, so users of env.config see what really runs.
        cfg = dataclasses.replace(cfg, physics_hz=cfg.resolved_physics_hz())
        self.config = cfg
        self.physics_hook: Callable[[PinPressionEnv], None] | None = None
        """Called after every physics step (loggers use it to record the lift between control
        steps); None in training, where it would only cost time."""
        self.manifest_path = Path(manifest).resolve()
        self.manifest = load_manifest(self.manifest_path)
        self.split = split
        self._objects = select_objects(self.manifest, split, str(self.manifest_path))
        self.object_ids = [o["id"] for o in self._objects]
        self._by_id = {o["id"]: o for o in self._objects}
        self.gripper_spec: GripperSpec = cfg.gripper_spec()
        self.n_pins = self.gripper_spec.n_pins
        self._substeps = cfg.physics_hz // cfg.control_hz
        self._dt = 1.0 / cfg.physics_hz
        self._encoder = get_encoder(cfg.encoder)
        self._feature_cache = Path(cfg.feature_cache) if cfg.feature_cache else None
        self._object_cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        size = observation_size(cfg.grid, cfg.max_steps)
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(size,), dtype=np.float32)
        """The flat state observation's space (the observation space in ``"state"`` mode)."""
        self.camera = InHandCamera(cfg.camera_settings(), self.gripper_spec.finger_area_m / 2)
        """The in-hand camera (curate.sim.camera): its intrinsics, and after reset its pose in
        the palm frame (``pos_palm``, ``rot_palm``) and clip planes."""
        self._noise_seed = 0
        self._noise_rng: np.random.Generator | None = None
        self.observation_space = self.state_space if cfg.observation == "state" else self._student_space()
        high = np.concatenate([np.full(self.n_pins, self.gripper_spec.travel_m), [1.0, 1.0]]).astype(np.float32)
        self.action_space = spaces.Box(np.zeros_like(high), high, dtype=np.float32)
        self.physics = sc.PhysicsConfig(
            physics_hz=cfg.physics_hz, solver_iterations=cfg.solver_iterations,
            object_lateral_friction=cfg.object_lateral_friction,
            object_rolling_friction=cfg.object_rolling_friction,
            pin_lateral_friction=cfg.pin_lateral_friction,
            pin_rolling_friction=cfg.pin_rolling_friction,
            pin_spinning_friction=cfg.pin_spinning_friction,
            pin_friction_anchor=cfg.pin_friction_anchor,
        )
        self._engine: Engine | None = None
        self._loaded = False
        self._pairs: dict[str, Any] = {}
        self.episode_spec: GripperSpec = self.gripper_spec
        """The gripper of the episode in progress: ``gripper_spec``, with the object's imprint
        fingers when ``fingers="imprint"``."""
        self._finger_store: Any = None
        self.current_object: dict[str, Any] = {}

    # -- object data -------------------------------------------------------------------------
    def _object_data(self, entry: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """points (n, 3) float32, normals (n, 3) float32, feature (512,) float32, cached."""
        from curate.manifest import resolve_path

        oid = entry["id"]
        if oid not in self._object_cache:
            pc = resolve_path(self.manifest_path, entry["pointcloud"])
            pts, nrm = load_pointcloud(pc)
            feat = object_feature(self._encoder, pc, self._feature_cache)
            self._object_cache[oid] = (pts, nrm, feat)
        return self._object_cache[oid]

    # -- fingers -----------------------------------------------------------------------------
    def finger_design(self) -> Any:
        """The imprint design this env loads (``curate.sim.fingers.FingerConfig``), or None for
        the flat jaws."""
        if not self.config.fingers:
            return None
        from curate.sim.fingers import FingerConfig

        return FingerConfig(yaw_deg=self.config.imprint_yaw_deg, clearance_mm=self.config.imprint_clearance_mm)

    def finger_pair(self, entry: dict[str, Any]) -> Any:
        """The object's stored imprint pair (``curate.sim.fingers.PairResult``), read once per
        object; CurateError naming the object when it was not built or was rejected."""
        from curate.sim.fingers.imprint import require_pair, store_for

        oid = entry["id"]
        if oid not in self._pairs:
            if self._finger_store is None:
                self._finger_store = store_for(self.manifest_path, self.manifest)
            self._pairs[oid] = require_pair(entry, self.manifest_path, self.finger_design(), self._finger_store)
        return self._pairs[oid]

    def require_fingers(self) -> None:
        """With ``fingers="imprint"``: check that every object of the split has its pair, and
        raise one CurateError naming those that do not (before any episode runs)."""
        if not self.config.fingers:
            return
        errors = []
        for entry in self._objects:
            try:
                self.finger_pair(entry)
            except CurateError as e:
                errors.append(str(e))
        if errors:
            more = f" (and {len(errors) - 3} more objects)" if len(errors) > 3 else ""
            raise CurateError("; ".join(errors[:3]) + more)

    def _episode_spec(self, entry: dict[str, Any]) -> GripperSpec:
        """The gripper of an episode on ``entry``: the env's, with the object's imprint fingers
        in place of the flat pads when ``fingers="imprint"``."""
        if not self.config.fingers:
            return self.gripper_spec
        return dataclasses.replace(self.gripper_spec, finger_meshes=self.finger_pair(entry).finger_meshes())

    # -- gymnasium API -----------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """New episode. ``options``: ``{"object": id}`` picks the object (else a seeded choice
        over the split); ``{"yaw_deg": a}`` fixes the yaw (else a seeded draw in
        +-``yaw_range_deg``). info: object_id, dataset, pointcloud, normals, stage, yaw_deg."""

        super().reset(seed=seed)
        # The camera and sensor noise draw from their own generator, seeded from np_random's
        # state without drawing from it, so the object and yaw draws are those of a state env.
        self._noise_seed = noise_seed(self.np_random)
        self._noise_rng = None
        options = options or {}
        if "object" in options and options["object"] is not None:
            oid = options["object"]
            if oid not in self._by_id:
                raise CurateError(f"{self.manifest_path}: object {oid!r} is not in split {self.split!r}")
            entry = self._by_id[oid]
        else:
            entry = self._objects[int(self.np_random.integers(len(self._objects)))]
        r = self.config.yaw_range_deg
        yaw = (float(self.np_random.uniform(-r, r)) if r > 0 else 0.0) + self.config.yaw_offset_deg
        if options.get("yaw_deg") is not None:
            # An explicit yaw (for measurements and replays) wins over the seeded draw.
            yaw = float(options["yaw_deg"])
        self.current_object = entry
        pts, nrm, feat = self._object_data(entry)
        self._feature = feat
        pos, quat = sc.object_start_pose(entry, pts, yaw, self.physics.grasp_xy)
        spec = self._episode_spec(entry)
        self.episode_spec = spec
        if self._engine is None:
            self._engine = make_engine(self.config.engine, **(
                self.config.mujoco_settings() if self.config.engine == "mujoco" else {}))
        self._loaded = False
        self._engine.load(entry, self.manifest_path, spec, self.physics, pos, quat,
                          self.config.drive_force())
        self._loaded = True
        self._t = 0.0
        self._step_i = 0
        self._stage = "ground"
        self._lift_target = 0.0
        self._targets = np.zeros(self._engine.n_drives)
        self._slot_targets = np.zeros(self.n_pins)
        self._penetration = 0.0
        self._mode: str | None = None
        self._q1 = 0.0
        self._t_grasp = 0.0
        self._t_lift = 0.0
        self._lifted = False
        self._success = False
        self._exit_extensions: np.ndarray | None = None
        self._yaw = yaw
        self._advance(int(round(self.config.settle_s * self.config.physics_hz)), lifting=False)
        self._start_com_z = float(self._engine.object_com()[2])
        info = {"object_id": entry["id"], "dataset": self._dataset(entry),
                "pointcloud": pts.copy(), "normals": nrm.copy(), "stage": self._stage, "yaw_deg": yaw}
        return self._output(info), info

    def step(self, action):
        if not self._loaded:
            raise CurateError("call reset() before step()")
        if self._stage == "done":
            raise CurateError("episode is over; call reset()")
        cfg = self.config
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.n_pins + 2,) or not np.isfinite(a).all():
            raise CurateError(f"action must be {self.n_pins + 2} finite values, got shape {a.shape}")
        slot_targets = np.clip(a[: self.n_pins], 0.0, self.gripper_spec.travel_m)
        chi1 = bool(a[self.n_pins] > cfg.chi_threshold)
        chi2 = bool(a[self.n_pins + 1] > cfg.chi_threshold)
        if cfg.mode == "chi1_0":
            chi1 = False
        elif cfg.mode == "chi1_1" and self._step_i == 0:
            chi1 = True
        last = self._step_i + 1 >= cfg.max_steps
        before = self._engine.slot_extensions()
        terminal = False
        applied = self._applied_action(a, slot_targets, chi1, chi2, last)
        if self._stage == "ground":
            self._set_targets(slot_targets)
            self._advance(self._substeps, lifting=False)
            self._t_grasp += self._substeps * self._dt
            if chi1 or chi2 or last:
                self._begin_lift()
                if chi1 and not chi2 and not last and cfg.mode != "gtl":
                    self._stage = "air"
                    self._mode = "GwL"
                else:
                    self._mode = "GtL"
                    terminal = True
        else:
            self._set_targets(slot_targets)
            self._advance(self._substeps, lifting=True)
            terminal = chi2 or last
        self._step_i += 1
        r_grasp = 0.0
        if terminal:
            self._finish()
            g = 1.0 if self._success else -1.0
            r_grasp = 2000.0 * g + 1000.0 * self._q1 - 250.0 * self._t_grasp - 50.0 * self._t_lift
        after = self._exit_extensions if self._exit_extensions is not None else self._engine.slot_extensions()
        moved = float(np.abs(after - before).sum())
        # Pin movement in centimetres, plus 10 per step taken (docs/observation.md).
        r_effici = -100.0 * moved - 10.0
        info = {
            "stage": self._stage, "step": self._step_i, "object_id": self.current_object["id"],
            "dataset": self._dataset(self.current_object), "r_grasp": r_grasp,
            "r_effici": r_effici, "mode": self._mode, "lifted": self._lifted,
            "success": self._success, "Q1": self._q1, "T_grasp": self._t_grasp,
            "T_lift": self._t_lift, "penetration_m": self._penetration, "pin_movement_m": moved,
            "applied_action": applied, "early_exit": self._exit_extensions is not None,
        }
        return self._output(info), float(r_grasp + r_effici), terminal, False, info

    def close(self) -> None:
        if self._engine is not None:
            self._engine.close()
            self._engine = None
            self._loaded = False

    # -- episode internals -------------------------------------------------------------------
    def _applied_action(self, a: np.ndarray, slot_targets: np.ndarray, chi1: bool, chi2: bool,
                        last: bool) -> np.ndarray:
        """The action as the ``gwl`` dynamics read what this step did, (n_pins + 2,) float32.

        Pins are the clipped targets. A chi whose decision the mode overrode is written as the
        decision (1.0 fires, 0.0 does not), so a replayed transition means the same thing in
        every mode: ``chi1_0`` drops chi1, ``chi1_1`` forces it at step 0, and in ``gtl`` a
        ground-stage chi1 ends the episode, which under ``gwl`` is chi1 and chi2 together.
        A chi the mode left alone keeps its raw value (the critic learns from it)."""
        n = self.n_pins
        out = np.concatenate([slot_targets, a[n:n + 2]]).astype(np.float32)
        thr = self.config.chi_threshold
        raw1, raw2 = bool(a[n] > thr), bool(a[n + 1] > thr)
        if chi1 != raw1:
            out[n] = 1.0 if chi1 else 0.0
        if self._stage == "ground" and self.config.mode == "gtl" and chi1 and not chi2 and not last:
            out[n + 1] = 1.0
        elif chi2 != raw2:
            out[n + 1] = 1.0 if chi2 else 0.0
        return out

    @staticmethod
    def _dataset(entry: dict[str, Any]) -> str:
        src = entry.get("source") or {}
        return str(src.get("dataset") or entry["id"].split("/", 1)[0])

    def _set_targets(self, slot_targets: np.ndarray) -> None:
        e = self._engine
        self._slot_targets = slot_targets.copy()
        if self.gripper_spec.kind == "pin":
            self._targets = slot_targets.copy()
        else:
            # A jaw follows the mean target of its finger's slots.
            self._targets = np.array([slot_targets[e.signs > 0].mean(), slot_targets[e.signs < 0].mean()])
        e.set_drive_targets(self._targets)

    def _advance(self, n: int, lifting: bool, watch_until: int = 0) -> int:
        """Run ``n`` physics steps; when ``lifting``, raise the lift target at lift_speed.

        ``watch_until`` > 0: every ``EXIT_CHECK_EVERY`` steps up to that many, stop early when
        the object is out of the gripper's reach for good (:meth:`_out_of_reach`). Returns the
        steps run."""
        e = self._engine
        top = self.config.lift_height_m
        rise = self.config.lift_speed_mps * self._dt
        for i in range(n):
            if i < watch_until and i % EXIT_CHECK_EVERY == 0 and self._out_of_reach():
                return i
            if lifting and self._lift_target < top:
                self._lift_target = min(top, self._lift_target + rise)
                e.set_lift_target(self._lift_target)
                self._t_lift += self._dt
            e.step()
            self._t += self._dt
            if self.physics_hook is not None:
                self.physics_hook(self)
            pen = e.deepest_penetration()
            if pen > self._penetration:
                self._penetration = pen
        return n

    def _out_of_reach(self) -> bool:
        """The object touches nothing of the gripper and cannot reach it again: the gripper
        only rises or holds from here, and the object's reach bound (the engine's
        ``reach_gap``) is below the gripper's lowest point by EXIT_MARGIN_M. Then the grasp
        has failed whatever the rest of the lift does."""
        e = self._engine
        return not e.touching() and e.reach_gap() > EXIT_MARGIN_M

    def _free_travel_s(self) -> float:
        """Time a free drive takes to cross its whole travel at the speed cap, plus 0.1 s."""
        return self.gripper_spec.travel_m / self.gripper_spec.pin_velocity_mps + 0.1

    def _skip(self, lift_steps: int, hold_steps: int) -> None:
        """After an early exit: the clock, the lift target and T_lift as the remaining steps
        would have left them (the same float operations, without the physics), and the final
        pin extensions as the full run ends them: free drives at their targets."""
        top = self.config.lift_height_m
        rise = self.config.lift_speed_mps * self._dt
        for _ in range(lift_steps):
            if self._lift_target < top:
                self._lift_target = min(top, self._lift_target + rise)
                self._t_lift += self._dt
            self._t += self._dt
        for _ in range(hold_steps):
            self._t += self._dt
        if self.gripper_spec.kind == "pin":
            self._exit_extensions = self._targets.copy()
        else:
            self._exit_extensions = np.where(self._engine.signs > 0, self._targets[0], self._targets[1])

    def _begin_lift(self) -> None:
        """Record the grasp at the moment the lift starts: its generalized Q1."""
        from curate.sim.q1 import generalized_q1

        self._lifted = True
        cts = self._engine.contacts()
        if not cts:
            self._q1 = 0.0
            return
        pts = np.array([c["position"] for c in cts])
        nrm = np.array([c["normal"] for c in cts])
        dist = np.maximum(np.array([c["distance"] for c in cts]), 0.0)
        mu = self.config.object_lateral_friction * self.config.pin_lateral_friction
        ext = self.current_object.get("extents_m")
        scale = float(max(ext)) / 2 if ext else None
        kw: dict[str, Any] = {"scale": scale}
        if self.config.q1_alpha is not None:
            kw["alpha"] = self.config.q1_alpha
        self._q1 = float(generalized_q1(pts, nrm, dist, mu, self._engine.object_com(), **kw))

    def _finish(self) -> None:
        """Complete the lift with the pins held, hold still, and judge success."""
        cfg = self.config
        steps_left = int(np.ceil((cfg.lift_height_m - self._lift_target) / (cfg.lift_speed_mps * self._dt) - 1e-9))
        hold = int(round(cfg.hold_s * cfg.physics_hz))
        # The pins must have time to reach their targets after an exit, so that the final
        # extensions reported (the targets) are the ones the full run ends with.
        last_check = steps_left + hold - int(np.ceil(self._free_travel_s() * cfg.physics_hz))
        watch = cfg.early_exit and hasattr(self._engine, "reach_gap") and last_check > 0
        done = 0
        if steps_left > 0:
            done = self._advance(steps_left, lifting=True, watch_until=last_check if watch else 0)
        if done == steps_left:
            done += self._advance(hold, lifting=False, watch_until=last_check - done if watch else 0)
        if done < steps_left + hold:
            self._skip(steps_left - min(done, steps_left), hold - max(0, done - steps_left))
            self._success = False
            self._stage = "done"
            return
        if cfg.success_rule == "touching":
            self._success = self._engine.touching()
            self._stage = "done"
            return
        rose = float(self._engine.object_com()[2]) - self._start_com_z
        self._success = bool(
            rose >= cfg.lift_height_m - cfg.success_drop_m
            and self._engine.touching()
            and self._penetration <= cfg.max_penetration_m
        )
        self._stage = "done"

    def _stage_step(self) -> tuple[np.ndarray, np.ndarray]:
        """The stage one-hot (3,) and the step one-hot (C,), float64."""
        stage = np.zeros(len(STAGES))
        stage[STAGES.index(self._stage)] = 1.0
        step = np.zeros(self.config.max_steps)
        step[min(self._step_i, self.config.max_steps - 1)] = 1.0
        return stage, step

    def _observe(self) -> np.ndarray:
        e = self._engine
        opos, oquat = e.object_pose()
        gpos, gquat = e.palm_pose()
        g_in_o = to_frame(gpos[None], opos, oquat)[0]
        gq_in_o = _quat_in_frame(gquat, oquat)
        stage, step = self._stage_step()
        f = pin_features(e)
        obs = np.concatenate([opos, oquat, self._feature, gpos, gquat, g_in_o, gq_in_o, stage, step,
                              f.ravel()]).astype(np.float32)
        return obs

    def _output(self, info: dict[str, Any]) -> np.ndarray | dict[str, np.ndarray]:
        """The observation of the configured kind; in ``"student"`` mode ``info["state"]``
        gets the state observation."""
        state = self._observe()
        if self.config.observation == "state":
            return state
        info["state"] = state
        return self._student_observation()

    def _student_space(self) -> spaces.Dict:
        s = self.config.camera_settings()
        h, w = s.height, s.width
        return spaces.Dict({
            "depth": spaces.Box(0.0, s.max_depth_m, shape=(h, w, 1), dtype=np.float32),
            "rgb": spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8),
            "pins": spaces.Box(0.0, self.gripper_spec.travel_m, shape=(self.n_pins,), dtype=np.float32),
            "stage": spaces.Box(0.0, 1.0, shape=(len(STAGES),), dtype=np.float32),
            "step": spaces.Box(0.0, 1.0, shape=(self.config.max_steps,), dtype=np.float32),
        })

    def _noise(self) -> np.random.Generator:
        """The episode's camera and sensor generator; the mount error is its first draw."""
        if self._noise_rng is None:
            self._noise_rng = np.random.default_rng(self._noise_seed)
            self.camera.reset(self._noise_rng)
        return self._noise_rng

    def camera_images(self) -> tuple[np.ndarray, np.ndarray]:
        """The in-hand camera now: rgb (H, W, 3) uint8 and depth (H, W) float32 metres, 0 where
        invalid, with the configured noise. Works in either observation mode."""
        if not self._loaded:
            raise CurateError("call reset() before camera_images()")
        rng = self._noise()
        return self.camera.capture(self._engine, rng)

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The in-hand camera's world position (3,) and axes (3, 3) (columns: image right,
        image down, optical axis), mount error included."""
        if not self._loaded:
            raise CurateError("call reset() before camera_pose()")
        self._noise()
        return self.camera.pose(*self._engine.palm_pose())

    def state_observation(self) -> np.ndarray:
        """The flat state observation now, whatever ``observation`` is configured (the
        teacher's input; docs/observation.md)."""
        if not self._loaded:
            raise CurateError("call reset() before state_observation()")
        return self._observe()

    def _student_observation(self) -> dict[str, np.ndarray]:
        """What the real gripper measures (docs/observation.md, "Student observation")."""
        rgb, depth = self.camera_images()
        rng = self._noise()
        pins = self._engine.slot_extensions()
        if self.config.pin_noise_m > 0:
            pins = pins + rng.normal(0.0, self.config.pin_noise_m, pins.shape)
        stage, step = self._stage_step()
        return {
            "depth": depth[:, :, None],
            "rgb": rgb,
            "pins": np.clip(pins, 0.0, self.gripper_spec.travel_m).astype(np.float32),
            "stage": stage.astype(np.float32),
            "step": step.astype(np.float32),
        }

    @property
    def step_index(self) -> int:
        """Control steps taken in this episode (the one in progress during a physics hook)."""
        return self._step_i

    def snapshot(self) -> dict[str, Any]:
        """The current sim state as plain python lists and floats (see the env contract)."""
        if not self._loaded:
            raise CurateError("call reset() before snapshot()")
        e = self._engine
        opos, oquat = e.object_pose()
        gpos, gquat = e.palm_pose()
        return {
            "t": self._t,
            "object_pose": {"position": opos.tolist(), "quaternion": oquat.tolist()},
            "gripper_pose": {"position": gpos.tolist(), "quaternion": gquat.tolist()},
            "pin_extensions": e.slot_extensions().tolist(),
            "pin_targets": self._slot_targets.tolist(),
            "contacts": [
                {"pin": c["pin"], "position": c["position"].tolist(), "normal": c["normal"].tolist(),
                 "force": c["force"], "distance": c["distance"]}
                for c in e.contacts()
            ],
            "stage": self._stage,
        }

    def split_observation(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """:func:`split_observation` with this env's grid and C."""
        return split_observation(obs, self.config.grid, self.config.max_steps)
