"""Foxglove-typed messages of an episode log, built with the official Foxglove SDK.

``/tf`` (``foxglove.FrameTransforms``), ``/scene`` (``foxglove.SceneUpdate``) and, in a log
with the in-hand camera, ``/camera/depth`` and ``/camera/rgb`` (``foxglove.RawImage``) and
``/camera/calibration`` (``foxglove.CameraCalibration``) are the SDK's own message types
(``foxglove.messages``), protobuf-encoded, with the schema the SDK ships (``get_schema()``: a
protobuf ``FileDescriptorSet``). The plain ``mcap`` reader reads them as bytes;
``mcap_protobuf.decoder.DecoderFactory`` (or :func:`decode`) turns them into messages.

The object is drawn from a *display mesh*: the visual mesh decimated to at most
:data:`DISPLAY_FACES` triangles (open3d quadric decimation), with coordinates snapped to a
:data:`MESH_GRID_M` grid. The full visual stays in the store and the manifest (its file name
and sha256 are in the entity's metadata). Coordinates on a power-of-two grid are doubles whose
low mantissa bits are zero, which zstd compresses to a third of their size; the grids are far
below what a 3D view shows.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

DISPLAY_FACES = 2000
"""Triangle budget of the display mesh written to ``/scene``: at 2,000 triangles a YCB object
costs about 11-12.5 KB of the log (zstd 18; an 800-face KIT one about 5 KB), and still shows
its shape in Foxglove's 3D panel."""

MESH_GRID_M = 2.0**-14
"""Display-mesh vertex grid, about 0.06 mm."""
PIN_GRID_M = 2.0**-16
"""Pin-tip sphere centre grid in ``/scene``, about 0.015 mm (the exact extensions are on
``/pins`` and ``/motion``)."""
PIN_TIP_RADIUS_M = 0.007
OBJECT_COLOR = (0.85, 0.55, 0.2, 1.0)
PIN_COLOR = (0.6, 0.65, 0.75, 1.0)
FINGER_COLOR = (0.2, 0.4, 0.8, 0.6)
"""Imprint fingers in the scene: the WSG50 jaws' blue, see-through, so the object shows inside."""

CAMERA_DEPTH = "/camera/depth"
CAMERA_RGB = "/camera/rgb"
CAMERA_CALIBRATION = "/camera/calibration"
CAMERA_TOPICS = (CAMERA_CALIBRATION, CAMERA_DEPTH, CAMERA_RGB)
CAMERA_FRAME = "camera"
"""The in-hand camera's frame: the computer-vision one (x image right, y image down, z along the
optical axis), which is what ``RawImage`` and ``CameraCalibration`` take ``frame_id`` to be."""
DEPTH_ENCODING = "16UC1"
DEPTH_UNIT_M = 1e-4
"""``/camera/depth`` pixel unit: 0.1 mm, the D405's own z16 unit, so 0-6.5535 m (the camera's
range is 4-50 cm). 16UC1 rather than 32FC1 metres because Foxglove draws 16-bit images through
its colour-map settings (turbo, min/max value), while 32FC1 is fixed grey from 0 (black) to 1
(white). The unit is also in the channel's metadata (``depth_unit_m``)."""

FOXGLOVE_TYPES = {"/tf": "FrameTransforms", "/scene": "SceneUpdate", CAMERA_CALIBRATION: "CameraCalibration",
                  CAMERA_DEPTH: "RawImage", CAMERA_RGB: "RawImage"}
"""Topic -> ``foxglove.messages`` class name of every Foxglove-typed channel."""


def schema_for(topic: str) -> tuple[str, str, bytes]:
    """(schema name, schema encoding, schema data) the SDK gives for ``topic``'s message type."""
    import foxglove.messages as fm

    s = getattr(fm, FOXGLOVE_TYPES[topic]).get_schema()
    return s.name, s.encoding, bytes(s.data)


def typed_channel(topic: str, context: Any) -> Any:
    """The SDK's typed channel for a Foxglove-typed ``topic`` (``foxglove.channels``)."""
    import foxglove.channels as fc

    metadata = {"depth_unit_m": repr(DEPTH_UNIT_M)} if topic == CAMERA_DEPTH else None
    return getattr(fc, FOXGLOVE_TYPES[topic] + "Channel")(topic, metadata=metadata, context=context)


def _stamp(ns: int) -> Any:
    import foxglove.messages as fm

    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _identity_pose(fm: Any, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def frame_transforms(ns: int, frames: dict[str, tuple[list[float], list[float]]],
                     parents: dict[str, str] | None = None) -> Any:
    """A ``foxglove.messages.FrameTransforms``: ``world`` (or the child's entry in
    ``parents``) -> each child frame.

    Args:
        ns: the transforms' timestamp, sim nanoseconds.
        frames: child frame id -> (position (3,), quaternion (4,) xyzw) in its parent's frame.
    """
    import foxglove.messages as fm

    ts = _stamp(ns)
    out = []
    for child, (p, q) in frames.items():
        out.append(fm.FrameTransform(
            timestamp=ts, parent_frame_id=(parents or {}).get(child, "world"), child_frame_id=child,
            translation=fm.Vector3(x=p[0], y=p[1], z=p[2]),
            rotation=fm.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
        ))
    return fm.FrameTransforms(transforms=out)


def mesh_update(ns: int, verts: np.ndarray, faces: np.ndarray, frame_id: str, metadata: dict[str, str],
                entity_id: str = "object", color: tuple[float, float, float, float] | None = None) -> Any:
    """A ``foxglove.messages.SceneUpdate`` with the object as one indexed triangle list, locked to
    ``frame_id`` (the mesh is in the object's own frame, metres, z up: no glTF axis turn).

    Args:
        ns: timestamp, sim nanoseconds.
        verts: (n, 3) vertices.
        faces: (m, 3) vertex indices.
        metadata: key -> value pairs shown with the entity.
        entity_id: the scene entity (``object``; an imprint finger is ``finger_<j>``).
        color: RGBA, 0-1 (default the object's).
    """
    import foxglove.messages as fm

    rgba = color or OBJECT_COLOR
    tri = fm.TriangleListPrimitive(
        pose=_identity_pose(fm),
        points=[fm.Point3(x=x, y=y, z=z) for x, y, z in np.asarray(verts, dtype=np.float64).tolist()],
        color=fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
        indices=np.asarray(faces, dtype=np.int64).reshape(-1).tolist(),
    )
    entity = fm.SceneEntity(
        timestamp=_stamp(ns), frame_id=frame_id, id=entity_id, frame_locked=True,
        lifetime=fm.Duration(0, 0),
        metadata=[fm.KeyValuePair(key=k, value=v) for k, v in metadata.items()],
        triangles=[tri],
    )
    return fm.SceneUpdate(entities=[entity])


def pins_update(ns: int, tips_gripper: np.ndarray, radius_m: float = PIN_TIP_RADIUS_M) -> Any:
    """A ``foxglove.messages.SceneUpdate`` with the pin tips as spheres in the gripper's frame,
    locked to it, so they ride along with ``/tf`` during the lift between control steps.

    Args:
        ns: timestamp, sim nanoseconds.
        tips_gripper: (n_pins, 3) tip sphere centres in the gripper frame.
    """
    import foxglove.messages as fm

    d = 2.0 * radius_m
    size = fm.Vector3(x=d, y=d, z=d)
    color = fm.Color(r=PIN_COLOR[0], g=PIN_COLOR[1], b=PIN_COLOR[2], a=PIN_COLOR[3])
    tips = snap(tips_gripper, PIN_GRID_M)
    spheres = [fm.SpherePrimitive(pose=_identity_pose(fm, x, y, z), size=size, color=color)
               for x, y, z in tips.tolist()]
    entity = fm.SceneEntity(timestamp=_stamp(ns), frame_id="gripper", id="pins", frame_locked=True,
                            lifetime=fm.Duration(0, 0), spheres=spheres)
    return fm.SceneUpdate(entities=[entity])


def depth_image(ns: int, depth: np.ndarray, frame_id: str = CAMERA_FRAME) -> Any:
    """A ``foxglove.messages.RawImage`` of a depth image (H, W) metres, 0 = invalid: ``16UC1``,
    little-endian, in :data:`DEPTH_UNIT_M` (rounded; past 6.5535 m it saturates)."""
    import foxglove.messages as fm

    d = np.asarray(depth, dtype=np.float64)
    d = d.reshape(d.shape[0], d.shape[1])
    k = np.clip(np.round(d / DEPTH_UNIT_M), 0, 65535).astype("<u2")
    h, w = k.shape
    return fm.RawImage(timestamp=_stamp(ns), frame_id=frame_id, width=w, height=h, encoding=DEPTH_ENCODING,
                       step=2 * w, data=k.tobytes())


def rgb_image(ns: int, rgb: np.ndarray, frame_id: str = CAMERA_FRAME) -> Any:
    """A ``foxglove.messages.RawImage`` of a colour image (H, W, 3) uint8: ``rgb8``."""
    import foxglove.messages as fm

    a = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))
    h, w = a.shape[:2]
    return fm.RawImage(timestamp=_stamp(ns), frame_id=frame_id, width=w, height=h, encoding="rgb8",
                       step=3 * w, data=a.tobytes())


def camera_calibration(ns: int, k: np.ndarray, width: int, height: int, frame_id: str = CAMERA_FRAME) -> Any:
    """A ``foxglove.messages.CameraCalibration`` of an undistorted pinhole camera with the
    (3, 3) camera matrix ``k``: ``plumb_bob`` with zero distortion, R the identity, P = [K | 0]."""
    import foxglove.messages as fm

    kk = np.asarray(k, dtype=np.float64).reshape(3, 3)
    p = np.concatenate([kk, np.zeros((3, 1))], axis=1)
    return fm.CameraCalibration(timestamp=_stamp(ns), frame_id=frame_id, width=int(width), height=int(height),
                                distortion_model="plumb_bob", D=[0.0] * 5, K=kk.reshape(-1).tolist(),
                                R=np.eye(3).reshape(-1).tolist(), P=p.reshape(-1).tolist())


def image_array(msg: dict[str, Any], depth_unit_m: float = DEPTH_UNIT_M) -> np.ndarray:
    """A decoded ``RawImage`` (:func:`decode`) as an array: ``rgb8`` (H, W, 3) uint8, ``16UC1``
    (H, W) float32 metres (``depth_unit_m`` a pixel value), ``32FC1`` (H, W) float32."""
    h, w, step, enc = int(msg["height"]), int(msg["width"]), int(msg["step"]), msg["encoding"]
    data = np.frombuffer(bytes(msg["data"]), dtype=np.uint8)[: h * step].reshape(h, step)
    if enc == "rgb8":
        return data[:, : 3 * w].reshape(h, w, 3).copy()
    if enc == "16UC1":
        k = data[:, : 2 * w].copy().view("<u2")
        # As the env computes a quantised depth: in float64, then float32.
        return (k.astype(np.float64) * float(depth_unit_m)).astype(np.float32)
    if enc == "32FC1":
        return data[:, : 4 * w].copy().view("<f4").astype(np.float32)
    raise ValueError(f"unsupported image encoding {enc!r}")


def delete_all(ns: int) -> bytes:
    """Encoded ``foxglove.SceneUpdate`` that deletes every entity (between episodes in ``serve``)."""
    import foxglove.messages as fm

    return fm.SceneUpdate(deletions=[fm.SceneEntityDeletion(timestamp=_stamp(ns), type=fm.SceneEntityDeletionType.All)]).encode()


# ------------------------------------------------------------------------ display mesh
def display_mesh(path: str | Path, budget: int = DISPLAY_FACES) -> tuple[np.ndarray, np.ndarray, int]:
    """The visual mesh at ``path`` reduced for display.

    Vertices that share a position are merged first (a textured OBJ splits them at UV seams,
    which decimation would treat as borders), then open3d's quadric decimation brings the mesh
    to at most ``budget`` triangles, and the vertices are snapped to :data:`MESH_GRID_M`.

    Returns:
        vertices (n, 3) float64 on the grid, faces (m, 3) int64 with m <= budget, and the
        source mesh's face count.
    """
    p = Path(path).resolve()
    st = p.stat()
    v, f, n = _display_mesh_cached(str(p), st.st_mtime_ns, st.st_size, int(budget))
    return v.copy(), f.copy(), n


@functools.lru_cache(maxsize=64)
def _display_mesh_cached(path: str, _mtime_ns: int, _size: int, budget: int) -> tuple[np.ndarray, np.ndarray, int]:
    # Keyed by mtime and size too, so a rebuilt store file is read again; an eval worker logs
    # the same few objects many times, and decimating a YCB mesh costs about 0.1-0.3 s.
    import trimesh

    loaded = trimesh.load(path, force="mesh", process=False)
    mesh = trimesh.Trimesh(vertices=np.asarray(loaded.vertices), faces=np.asarray(loaded.faces), process=True)
    n_src = int(len(loaded.faces))
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if len(f) > budget:
        v, f = _decimate(v, f, budget)
    v, f = spatial_order(snap(v, MESH_GRID_M), f)
    return v, f, n_src


def spatial_order(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same mesh with its vertices in Morton (Z-curve) order of their grid cells and the
    faces sorted by their lowest vertex (each face's own vertex order, so its winding, kept).

    Neighbouring vertices then share their leading coordinate bytes and a face's indices are
    close to its neighbours', which zstd compresses about 10 % smaller (1-2 KB of a YCB
    object's 2,000-triangle mesh).

    Args:
        v: (n, 3) vertices.
        f: (m, 3) vertex indices.

    Returns:
        vertices (n, 3) and faces (m, 3), renumbered.
    """
    if len(v) == 0:
        return v, f
    q = np.round((v - v.min(0)) / MESH_GRID_M).astype(np.int64)
    key = np.zeros(len(v), dtype=np.int64)
    for bit in range(20):  # 20 bits a coordinate: 64 m at the mesh grid, far beyond any object
        for d in range(3):
            key |= ((q[:, d] >> bit) & 1) << (3 * bit + d)
    order = np.lexsort((np.arange(len(v)), key))
    new_index = np.empty(len(v), dtype=np.int64)
    new_index[order] = np.arange(len(v))
    f = new_index[f]
    return v[order], f[np.argsort(f.min(1), kind="stable")]


def snap(x: np.ndarray, grid: float) -> np.ndarray:
    """``x`` rounded to multiples of ``grid`` (a power of two, so the result is exact)."""
    return np.round(np.asarray(x, dtype=np.float64) / grid) * grid


def _decimate(v: np.ndarray, f: np.ndarray, budget: int) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    src = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    m = src.simplify_quadric_decimation(target_number_of_triangles=int(budget))
    m.remove_degenerate_triangles()
    m.remove_unreferenced_vertices()
    if len(m.triangles) > budget:
        # Quadric decimation keeps the topology, so a mesh of high genus stops above the
        # budget (KIT's Glassbowl as repaired: genus about 350, stuck at 3,502 triangles).
        # Vertex clustering merges across handles; the grid grows until the mesh fits.
        mv, mf = np.asarray(m.vertices), np.asarray(m.triangles)
        voxel = float(np.median(np.linalg.norm(mv[mf[:, 1]] - mv[mf[:, 0]], axis=1)))
        for _ in range(40):
            c = src.simplify_vertex_clustering(voxel_size=voxel)
            c.remove_degenerate_triangles()
            c.remove_duplicated_triangles()
            c.remove_unreferenced_vertices()
            if len(c.triangles) <= budget:
                m = c
                break
            voxel *= 1.1
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)


# ------------------------------------------------------------------------ decoding
@functools.lru_cache(maxsize=16)
def _message_class(schema_name: str, schema_data: bytes) -> Callable[[bytes], Any]:
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    dec = DecoderFactory().decoder_for("protobuf", Schema(id=1, name=schema_name, encoding="protobuf", data=schema_data))
    if dec is None:
        raise ValueError(f"no protobuf decoder for schema {schema_name!r}")
    return dec


def decode(schema_name: str, schema_data: bytes, data: bytes) -> dict[str, Any]:
    """A protobuf message of a Foxglove channel as a dict: field names as in the schema,
    every field present (defaults included), timestamps as ``{"sec", "nsec"}``."""
    msg = _message_class(schema_name, bytes(schema_data))(data)
    return _to_dict(msg)


def _to_dict(msg: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for field in msg.DESCRIPTOR.fields:
        value = getattr(msg, field.name)
        if field.message_type is not None:
            conv = _timestamp_dict if field.message_type.full_name in _TIME_TYPES else _to_dict
            out[field.name] = [conv(x) for x in value] if _is_repeated(field) else conv(value)
        elif _is_repeated(field):
            out[field.name] = list(value)
        elif field.enum_type is not None:
            out[field.name] = int(value)
        else:
            out[field.name] = value
    return out


_TIME_TYPES = ("google.protobuf.Timestamp", "google.protobuf.Duration")


def _timestamp_dict(msg: Any) -> dict[str, int]:
    return {"sec": int(msg.seconds), "nsec": int(msg.nanos)}


def _is_repeated(field: Any) -> bool:
    # protobuf >= 5 has is_repeated; older releases only the label.
    rep = getattr(field, "is_repeated", None)
    return bool(rep) if rep is not None else field.label == field.LABEL_REPEATED
