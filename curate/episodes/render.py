"""Render episode logs to an animated GIF: ``curate logs render LOG... --out FILE.gif``.

The scene is rebuilt from the log alone (manifest path and object id give the object's URDF,
``env_config`` gives the gripper), in a DIRECT PyBullet client. Every logged frame (the control
steps and the ``/motion`` poses between them, in time order) is *posed*, never simulated: the
object, the gripper and each pin are reset to their logged values, then drawn with PyBullet's
CPU TinyRenderer, so no display or GPU is needed and the picture is exactly what was logged.

Several logs play one after another (``layout="sequence"``), each ending on its result held for
``pause_s``, or side by side on a common frame clock (``layout="tiles"``), a finished episode
holding its last frame until the longest one ends.

``hand_camera`` (``--hand-camera depth|rgb|both``) puts what the in-hand camera saw beside each
picture, from a log that carries it (``/camera/depth``, ``/camera/rgb``): the image of the last
control step at or before the frame, scaled up pixel for pixel; depth in a colour map of inverse
depth (near red, far blue, invalid black).
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from curate.bullet import import_pybullet
from curate.episodes.reader import LogError, expand_logs, read_episode

LAYOUTS = ("sequence", "tiles")
CAMERAS = ("follow", "fixed")
HAND_CAMERA = ("depth", "rgb", "both")
"""What ``--hand-camera`` puts beside the scene."""
OBJECT_RGBA = (0.62, 0.28, 0.72, 1.0)
"""The object's colour: manifest URDFs carry no material, and PyBullet's default white would
vanish against the ground; purple stands apart from the orange pin tips, the grey plates, the
WSG50's blue jaws and the blue and white ground."""
GIF_COLOURS = 128
_TOPICS = ["/object/pose", "/gripper/pose", "/pins", "/info", "/motion", "/episode/result"]
_LIFT_EPS_M = 1e-4
_HOLD_ABOVE_M = 0.005


@dataclass
class Frame:
    """One logged instant to draw."""

    t: float
    object_position: list[float]
    object_quaternion: list[float]
    gripper_position: list[float]
    gripper_quaternion: list[float]
    pins: list[float]
    step: int
    """The control step shown: the one completed (control frames) or in progress (motion)."""
    label: str
    """The stage (``ground``/``air``/``done``), with ``lifting``/``holding`` between steps."""
    terminal: bool = False


@dataclass
class EpisodeFrames:
    """The frames of one log and what the caption needs from its metadata and result."""

    path: Path
    object_id: str
    max_steps: int
    env_config: dict[str, Any]
    manifest_path: Path
    frames: list[Frame]
    success: bool | None
    q1: float | None
    mode: str | None
    camera: list[Any] = field(default_factory=list)
    """The in-hand camera's images (``reader.CameraImages``), read only for ``hand_camera``."""


@dataclass
class RenderReport:
    """What :func:`render_logs` wrote."""

    out: Path
    frames: int
    """Frames in the GIF file."""
    width: int
    height: int
    episodes: int
    seconds: float
    render_seconds: float
    """Time spent posing and rendering (TinyRenderer), without reading logs or writing the GIF."""
    rendered: int
    """Frames drawn by PyBullet (tiles draw one per episode per GIF frame)."""
    bytes: int = 0
    per_episode: list[int] = field(default_factory=list)
    """Logged frames shown of each episode (after ``every``)."""

    @property
    def ms_per_frame(self) -> float:
        return 1000.0 * self.render_seconds / max(1, self.rendered)


def parse_size(text: str) -> tuple[int, int]:
    """``"320x240"`` -> (320, 240)."""
    from curate.errors import CurateError

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CurateError(f"--size must look like 320x240, not {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise CurateError(f"--size {text}: each side must be 16 to 4096 pixels")
    return w, h


# --------------------------------------------------------------------------- reading
def ordered_logs(paths: Iterable[str | Path]) -> list[Path]:
    """Log files in the order given, each folder's (searched recursively) in name order, so
    in episode order; a file named twice plays once."""
    out: list[Path] = []
    seen: set[Path] = set()
    for p in paths:
        for f in expand_logs([p]):
            key = f.resolve()
            if key not in seen:
                seen.add(key)
                out.append(f)
    return out


def load_frames(path: str | Path, manifest: str | Path | None = None, camera: bool = False) -> EpisodeFrames:
    """The frames of the log at ``path`` in time order, labelled for the caption.

    Args:
        path: an episode MCAP written by ``curate eval``.
        manifest: the manifest to take the object from (default: the path logged).
        camera: read the in-hand camera's images too (a LogError if the log has none).
    """
    from curate.episodes.foxglove_msgs import CAMERA_DEPTH, CAMERA_RGB

    path = Path(path)
    ep = read_episode(path, _TOPICS + [CAMERA_DEPTH, CAMERA_RGB] if camera else _TOPICS)
    if camera and not ep.has_camera:
        raise LogError(f"{path}: logged without the in-hand camera (a student env logs it, a state env "
                       f"with `curate eval --log-camera`); leave out --hand-camera")
    meta = ep.metadata
    for key in ("object_id", "env_config"):
        if key not in meta:
            raise LogError(f"{path}: metadata lacks {key!r}; cannot rebuild the scene")
    if manifest is None and "manifest_path" not in meta:
        raise LogError(f"{path}: metadata lacks 'manifest_path' (pass --manifest)")
    mpath = Path(manifest) if manifest is not None else Path(meta["manifest_path"])
    if not mpath.is_file():
        raise LogError(f"{path}: manifest {mpath} not found (pass --manifest)")
    cfg = dict(meta["env_config"])

    by_step = {k: {m["step"]: m for m in ep.messages(k)} for k in ("/object/pose", "/gripper/pose", "/pins", "/info")}
    control: list[tuple[float, int, dict[str, Any]]] = []
    for step, info in sorted(by_step["/info"].items()):
        op, gp, pins = (by_step[k].get(step) for k in ("/object/pose", "/gripper/pose", "/pins"))
        if op is None or gp is None:
            continue  # a step cut short by a crash: nothing to pose
        control.append((float(info["t"]), int(step), {
            "object_position": op["position"], "object_quaternion": op["quaternion"],
            "gripper_position": gp["position"], "gripper_quaternion": gp["quaternion"],
            "pins": pins["extensions_m"] if pins else [], "info": info,
        }))
    if not control and not ep.messages("/motion"):
        raise LogError(f"{path}: no poses logged (no /object/pose or /motion messages)")

    # (t, is_control, payload); a /motion pose logged at a control step's time is that step.
    control_times = {round(t, 6) for t, _, _ in control}
    raw: list[tuple[float, bool, dict[str, Any]]] = [(t, True, {**d, "step": s}) for t, s, d in control]
    for m in ep.messages("/motion"):
        if round(float(m["t"]), 6) in control_times:
            continue
        raw.append((float(m["t"]), False, {
            "object_position": m["object_position"], "object_quaternion": m["object_quaternion"],
            "gripper_position": m["gripper_position"], "gripper_quaternion": m["gripper_quaternion"],
            "pins": m["pin_extensions_m"], "step": int(m["step"]),
        }))
    raw.sort(key=lambda r: (r[0], not r[1]))

    frames: list[Frame] = []
    stage = "ground"
    prev_z: float | None = None
    start_z = float(raw[0][2]["gripper_position"][2])
    next_control = 0
    for t, is_control, d in raw:
        z = float(d["gripper_position"][2])
        terminal = False
        if is_control:
            info = d["info"]
            stage = str(info.get("stage") or stage)
            step = int(d["step"])
            terminal = bool(info.get("terminated") or info.get("truncated"))
            next_control += 1
        else:
            # A /motion pose belongs to the step the next control record closes.
            step = control[next_control][1] if next_control < len(control) else int(d["step"]) + 1
        # The final lift and hold run inside the last step, under its stage: say what they are.
        if terminal or stage == "done":
            label = stage
        elif prev_z is not None and z - prev_z > _LIFT_EPS_M:
            label = f"{stage} · lifting"
        elif z - start_z > _HOLD_ABOVE_M:
            label = f"{stage} · holding"
        else:
            label = stage
        prev_z = z
        frames.append(Frame(
            t=t, object_position=list(d["object_position"]), object_quaternion=list(d["object_quaternion"]),
            gripper_position=list(d["gripper_position"]), gripper_quaternion=list(d["gripper_quaternion"]),
            pins=list(d["pins"]), step=step, label=label, terminal=terminal,
        ))

    result = (ep.messages("/episode/result") or [None])[-1]
    final = ep.final_info or {}
    done = result is not None or bool(final.get("terminated") or final.get("truncated"))
    src = result if result is not None else final
    return EpisodeFrames(
        path=path, object_id=str(meta["object_id"]), max_steps=int(cfg.get("max_steps", 11)),
        env_config=cfg, manifest_path=mpath, frames=frames,
        success=bool(src.get("success")) if done else None,
        q1=float(src["Q1"]) if done and src.get("Q1") is not None else None,
        mode=src.get("mode") if done else None,
        camera=ep.camera if camera else [],
    )


def select_frames(frames: Sequence[Frame], every: int) -> list[Frame]:
    """Every ``every``-th frame, always keeping the last (it shows the result)."""
    if every < 1:
        from curate.errors import CurateError

        raise CurateError("--every must be at least 1")
    picked = list(frames[::every])
    if frames and picked[-1] is not frames[-1]:
        picked.append(frames[-1])
    return picked


# --------------------------------------------------------------------------- drawing
class SceneRenderer:
    """One DIRECT PyBullet client that poses logged episodes and draws them with TinyRenderer."""

    def __init__(self, width: int, height: int, camera: str = "follow", shadows: bool = False):
        from curate.errors import CurateError

        p = import_pybullet()
        if camera not in CAMERAS:
            raise CurateError(f"camera must be one of {', '.join(CAMERAS)}, not {camera!r}")
        self.p = p
        self.width, self.height, self.camera, self.shadows = width, height, camera, shadows
        self.client = p.connect(p.DIRECT)
        # The gripper URDF goes to a folder of our own that is gone afterwards, not the shared
        # cache: rendering writes nothing but the GIF.
        self._tmp = tempfile.TemporaryDirectory(prefix="curate-render-")
        self._proj = p.computeProjectionMatrixFOV(40.0, width / height, 0.01, 3.0, physicsClientId=self.client)
        self._scene: Any = None

    def close(self) -> None:
        from curate.sim.scene import disconnect

        disconnect(self.client)
        self._tmp.cleanup()

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def load(self, ep: EpisodeFrames) -> None:
        """Build ``ep``'s world: ground, its object at the first logged pose, its gripper."""
        from curate.errors import CurateError
        from curate.manifest import load_manifest, resolve_path
        from curate.sim.gripper import GripperSpec
        from curate.sim.scene import PhysicsConfig, build_scene

        m = load_manifest(ep.manifest_path)
        entry = next((o for o in m.get("objects", []) if o.get("id") == ep.object_id), None)
        if entry is None:
            raise LogError(f"{ep.path}: object {ep.object_id!r} is not in manifest {ep.manifest_path}")
        urdf = resolve_path(ep.manifest_path, entry["urdf"])
        if not urdf.is_file():
            raise LogError(f"{ep.path}: object URDF {urdf} (from manifest {ep.manifest_path}) not found")
        cfg = ep.env_config
        try:
            spec = GripperSpec(kind=str(cfg.get("gripper", "pin")), grid=int(cfg.get("grid", 4)))
            if cfg.get("fingers") == "imprint":
                # The episode's imprint fingers, from the store, in place of the flat pads.
                from dataclasses import replace

                from curate.sim.fingers import FingerConfig, require_pair

                design = FingerConfig(yaw_deg=float(cfg.get("imprint_yaw_deg", 0.0)),
                                      clearance_mm=float(cfg.get("imprint_clearance_mm", 1.0)))
                spec = replace(spec, finger_meshes=require_pair(entry, ep.manifest_path, design).finger_meshes())
        except CurateError as e:
            raise LogError(f"{ep.path}: env_config names no buildable gripper ({e})") from None
        f0 = ep.frames[0]
        self._scene = build_scene(
            self.client, urdf, spec, PhysicsConfig(), np.asarray(f0.object_position), np.asarray(f0.object_quaternion),
            spec.pin_force_n, gripper_dir=Path(self._tmp.name),
        )
        p, s = self.p, self._scene
        for link in range(-1, p.getNumJoints(s.obj, physicsClientId=self.client)):
            p.changeVisualShape(s.obj, link, rgbaColor=list(OBJECT_RGBA), physicsClientId=self.client)
        # Each drive joint takes the extension of the first slot it moves (a WSG50 jaw moves a
        # whole finger of slots, all logged with the same value).
        self._drive_slot = [int(np.flatnonzero(s.slot_drive == j)[0]) for j in range(len(s.drive_joints))]
        p.resetJointState(s.gripper, s.lift_joint, 0.0, physicsClientId=self.client)

    def pose(self, f: Frame) -> None:
        """Put the object, gripper and pins where ``f`` says (no physics step)."""
        p, s, c = self.p, self._scene, self.client
        # Logged object poses are the URDF link frame; PyBullet's base pose is the COM frame.
        com = p.multiplyTransforms(f.object_position, f.object_quaternion, *s.object_inertial)
        p.resetBasePositionAndOrientation(s.obj, com[0], com[1], physicsClientId=c)
        # The logged gripper pose is the palm frame, which is the base frame (the lift stays 0).
        p.resetBasePositionAndOrientation(s.gripper, f.gripper_position, f.gripper_quaternion, physicsClientId=c)
        if f.pins:
            for joint, slot in zip(s.drive_joints, self._drive_slot):
                if slot < len(f.pins):
                    p.resetJointState(s.gripper, joint, float(f.pins[slot]), physicsClientId=c)

    def view(self, f: Frame) -> list[float]:
        p = self.p
        gx, gy, gz = f.gripper_position
        if self.camera == "follow":
            # Nearly side-on from an open side of the gripper (along x), a little above, so the
            # object shows between the fingers with the pin tips around it; riding with the palm
            # keeps both in frame through the lift.
            return p.computeViewMatrixFromYawPitchRoll([gx, gy, gz - 0.005], 0.27, 75.0, -12.0, 0.0, 2,
                                                       physicsClientId=self.client)
        # Fixed: the whole lift, ground to the 30 cm top (palm at 34 cm), in one frame.
        return p.computeViewMatrixFromYawPitchRoll([gx, gy, 0.2], 0.7, 75.0, -12.0, 0.0, 2,
                                                   physicsClientId=self.client)

    def draw(self, f: Frame) -> np.ndarray:
        """(height, width, 3) uint8 image of frame ``f``."""
        p = self.p
        self.pose(f)
        _, _, rgba, _, _ = p.getCameraImage(
            self.width, self.height, self.view(f), self._proj, renderer=p.ER_TINY_RENDERER,
            lightDirection=[0.5, 0.8, 1.2], shadow=int(self.shadows), physicsClientId=self.client,
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[:, :, :3]


@functools.lru_cache(maxsize=16)
def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return ImageFont.load_default()


def _fitting_font(d: Any, text: str, width: int, size: int) -> Any:
    """The largest default font up to ``size`` px in which ``text`` fits ``width`` (min 8 px)."""
    while size > 8 and d.textlength(text, font=_font(size)) > width:
        size -= 1
    return _font(size)


def caption(img: np.ndarray, ep: EpisodeFrames, f: Frame, final: bool) -> Any:
    """The frame as a PIL image with the object id, step, stage and time across the top, and
    the outcome (SUCCESS/FAIL, mode, Q1) across the bottom once the episode is over."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    w, h = im.size
    size = max(9, round(h / 20))
    d = ImageDraw.Draw(im, "RGBA")
    status = f"step {f.step}/{ep.max_steps} · {f.label} · t {f.t:.2f} s"
    font = _fitting_font(d, max(ep.object_id, status, key=len), w - 8, size)
    line = font.size + 2 if hasattr(font, "size") else size + 2
    d.rectangle([0, 0, w, 2 * line + 4], fill=(0, 0, 0, 140))
    d.text((4, 2), ep.object_id, font=font, fill=(255, 255, 255, 255))
    d.text((4, 2 + line), status, font=font, fill=(230, 230, 230, 255))
    if final and ep.success is not None:
        extra = " · ".join(x for x in (ep.mode, f"Q1 {ep.q1:.3f}" if ep.q1 is not None else None) if x)
        text = ("SUCCESS" if ep.success else "FAIL") + (f"   {extra}" if extra else "")
        big = _fitting_font(d, text, w - 12, round(size * 1.5))
        bh = (big.size if hasattr(big, "size") else size) + 10
        colour = (40, 170, 70, 220) if ep.success else (200, 45, 45, 220)
        d.rectangle([0, h - bh, w, h], fill=colour)
        d.text((6, h - bh + 4), text, font=big, fill=(255, 255, 255, 255))
    return im


# --------------------------------------------------------------------------- the hand camera
@functools.lru_cache(maxsize=1)
def _turbo() -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps["turbo"](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)


def depth_colours(depth: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """(H, W, 3) uint8 of a depth image (H, W) metres: turbo over inverse depth from ``far_m``
    (blue) to ``near_m`` (red), so the few centimetres in front of the palm get most of the
    colours; 0 (invalid) is black."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    x = (inv - 1.0 / far_m) / (1.0 / near_m - 1.0 / far_m)
    out = _turbo()[np.clip(np.round(x * 255.0), 0, 255).astype(np.intp)]
    out[~valid] = 0
    return out


def camera_at(ep: EpisodeFrames, t: float) -> Any:
    """The in-hand camera's images of the last control step at or before sim time ``t`` (the
    first step's before it)."""
    times = [c.t for c in ep.camera]
    i = int(np.searchsorted(times, t + 1e-9, side="right")) - 1
    return ep.camera[max(i, 0)]


def camera_panel_width(eps: Sequence[EpisodeFrames], height: int) -> int:
    """The panel's width beside a picture ``height`` px high: two camera images stacked at
    half the height each, in the first log's image aspect."""
    first = next((c for ep in eps for c in ep.camera), None)
    img = first.depth if first is not None and first.depth is not None else getattr(first, "rgb", None)
    aspect = img.shape[1] / img.shape[0] if img is not None else 96 / 56
    return max(16, int(round(height / 2 * aspect)))


def beside(im: Any, ep: EpisodeFrames, f: Frame, what: str, panel_w: int) -> Any:
    """The captioned picture ``im`` with the in-hand camera at ``f`` in a panel to its right:
    ``what`` is ``depth``, ``rgb`` or ``both`` (depth above rgb)."""
    from PIL import Image, ImageDraw

    w, h = im.size
    sheet = Image.new("RGB", (w + panel_w, h), (24, 24, 24))
    sheet.paste(im, (0, 0))
    cam = camera_at(ep, f.t)
    cfg = ep.env_config
    near, far = float(cfg.get("camera_min_depth_m", 0.04)), float(cfg.get("camera_max_depth_m", 0.5))
    shown = [("depth", None if cam.depth is None else depth_colours(cam.depth, near, far)), ("rgb", cam.rgb)]
    shown = [(name, a) for name, a in shown if what in (name, "both")]
    slot_h = h // len(shown)
    d = ImageDraw.Draw(sheet)
    font = _font(max(8, round(h / 24)))
    for k, (name, a) in enumerate(shown):
        top = k * slot_h
        if a is not None:
            a = np.asarray(a, dtype=np.uint8)
            scale = min(panel_w / a.shape[1], slot_h / a.shape[0])
            size = (max(1, int(a.shape[1] * scale)), max(1, int(a.shape[0] * scale)))
            # Nearest: the student's pixels as they were, not smoothed.
            pic = Image.fromarray(a).resize(size, Image.Resampling.NEAREST)
            sheet.paste(pic, (w + (panel_w - size[0]) // 2, top + (slot_h - size[1]) // 2))
        label = name if a is not None else f"{name}: not logged"
        # On a dark backing: the rgb image can be as light as the text.
        d.rectangle(d.textbbox((w + 3, top + 2), label, font=font), fill=(0, 0, 0))
        d.text((w + 3, top + 2), label, font=font, fill=(255, 255, 255))
    return sheet


# --------------------------------------------------------------------------- the GIF
def render_logs(
    logs: Iterable[str | Path],
    out: str | Path,
    *,
    fps: float = 20.0,
    size: tuple[int, int] = (320, 240),
    every: int = 1,
    manifest: str | Path | None = None,
    layout: str = "sequence",
    columns: int | None = None,
    camera: str = "follow",
    shadows: bool = False,
    pause_s: float = 1.0,
    hand_camera: str | None = None,
) -> RenderReport:
    """Render episode logs into one animated GIF at ``out``.

    Args:
        logs: episode MCAP files, in the order to show them.
        out: the GIF to write (atomically: a temporary file beside it, then a rename).
        fps: GIF frames per second. At the default 20 and ``--log-hz 20`` logs, the lift plays
            in real time.
        size: (width, height) of one episode's picture, pixels.
        every: keep every N-th logged frame (the last is always kept).
        manifest: manifest to take the objects from (default: each log's own).
        layout: ``"sequence"`` (one after another) or ``"tiles"`` (side by side).
        columns: tiles per row (default: all in one row, up to 4).
        camera: ``"follow"`` (riding with the gripper) or ``"fixed"`` (ground to 35 cm).
        shadows: cast shadows (they show the height in the fixed view; 1.5-2x the cost).
        pause_s: how long each episode's last frame (its result) stays up.
        hand_camera: ``"depth"``, ``"rgb"`` or ``"both"`` puts the logged in-hand camera beside
            each picture (``size`` stays the scene's; the panel widens the frame); None, no panel.
    """
    from PIL import Image

    from curate.errors import CurateError

    if layout not in LAYOUTS:
        raise CurateError(f"layout must be one of {', '.join(LAYOUTS)}, not {layout!r}")
    if not fps > 0:
        raise CurateError("--fps must be positive")
    if pause_s < 0:
        raise CurateError("--pause must not be negative")
    if hand_camera is not None and hand_camera not in HAND_CAMERA:
        raise CurateError(f"hand_camera must be one of {', '.join(HAND_CAMERA)}, not {hand_camera!r}")
    out = Path(out)
    if out.suffix.lower() != ".gif":
        raise CurateError(f"{out}: the output must be a .gif file")
    paths = [Path(x) for x in logs]
    if not paths:
        raise CurateError("no logs to render")
    t0 = time.perf_counter()
    episodes = [load_frames(x, manifest, camera=hand_camera is not None) for x in paths]
    picked = [select_frames(ep.frames, every) for ep in episodes]
    frame_ms = 1000.0 / fps
    width, height = size
    panel_w = camera_panel_width(episodes, height) if hand_camera is not None else 0
    tile_w = width + panel_w
    rendered = [0]
    render_s = [0.0]

    def timed(r: SceneRenderer, ep: EpisodeFrames, f: Frame, final: bool) -> Any:
        t = time.perf_counter()
        img = r.draw(f)
        render_s[0] += time.perf_counter() - t
        rendered[0] += 1
        im = caption(img, ep, f, final)
        return beside(im, ep, f, hand_camera, panel_w) if hand_camera is not None else im

    durations: list[int]
    if layout == "sequence":
        durations = []
        for frames in picked:
            durations += [_ms(frame_ms)] * len(frames)
            durations[-1] = _ms(frame_ms + 1000.0 * pause_s)

        def images(r: SceneRenderer) -> Iterator[Any]:
            for ep, frames in zip(episodes, picked):
                r.load(ep)
                for i, f in enumerate(frames):
                    yield timed(r, ep, f, i == len(frames) - 1)

        gif_w, gif_h = tile_w, height
    else:
        n = len(episodes)
        cols = max(1, min(columns or min(n, 4), n))
        rows = math.ceil(n / cols)
        length = max(len(f) for f in picked)
        durations = [_ms(frame_ms)] * length
        durations[-1] = _ms(frame_ms + 1000.0 * pause_s)
        gif_w, gif_h = cols * tile_w, rows * height

        def images(r: SceneRenderer) -> Iterator[Any]:
            # Render tile by tile (one world built per episode), then compose the GIF frames.
            tiles: list[list[Any]] = []
            for ep, frames in zip(episodes, picked):
                r.load(ep)
                tiles.append([timed(r, ep, f, i == len(frames) - 1) for i, f in enumerate(frames)])
            for k in range(length):
                sheet = Image.new("RGB", (gif_w, gif_h), (255, 255, 255))
                for i, col in enumerate(tiles):
                    sheet.paste(col[min(k, len(col) - 1)], ((i % cols) * tile_w, (i // cols) * height))
                yield sheet

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    try:
        with SceneRenderer(width, height, camera, shadows) as r:
            stream = (_palette(im) for im in images(r))
            first = next(stream)
            first.save(tmp, format="GIF", save_all=True, append_images=stream, duration=durations,
                       loop=0, optimize=False, disposal=1)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    with Image.open(out) as written:
        # Pillow folds a frame identical to the one before into it (adding up the delays), so
        # the file may hold fewer frames than were drawn.
        n_frames = int(getattr(written, "n_frames", 1))
    return RenderReport(
        out=out, frames=n_frames, width=gif_w, height=gif_h, episodes=len(episodes),
        seconds=time.perf_counter() - t0, render_seconds=render_s[0], rendered=rendered[0],
        bytes=out.stat().st_size, per_episode=[len(f) for f in picked],
    )


def _palette(im: Any) -> Any:
    """``im`` reduced to 128 colours, no dithering: flat shading needs no more, and against
    Pillow's own conversion the GIF comes out less than half the size and encodes about 7x
    faster (measured: 0.3 s instead of 2 s for 132 frames of 320x240)."""
    from PIL import Image

    return im.quantize(colors=GIF_COLOURS, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)


def _ms(x: float) -> int:
    # GIF delays are in 10 ms units; Pillow rounds the rest away.
    return max(20, int(round(x / 10.0)) * 10)


def format_report(r: RenderReport) -> str:
    return (f"wrote {r.out}: {r.frames} frames of {r.width}x{r.height}, {r.bytes / 1024:.0f} KiB, from "
            f"{r.episodes} episode(s) ({' + '.join(map(str, r.per_episode))} logged frames); "
            f"TinyRenderer {r.ms_per_frame:.1f} ms per frame over {r.rendered}, {r.seconds:.1f} s in all")
