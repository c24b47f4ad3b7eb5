"""Per-pin interaction features (the ``f`` part of the observation).

For each pin slot, 15 + n_pins values (47 for the 4x4 gripper's 32 pins):

| offset | size | value |
|---|---|---|
| 0 | 3 | tip front point, world frame (m) |
| 3 | 3 | tip front point, object frame (m) |
| 6 | 3 | ray hit point, world frame (m) |
| 9 | 3 | ray hit point, object frame (m) |
| 12 | 1 | tip-surface distance along the pin axis (m; negative = tip inside) |
| 13 | 1 | extension (m, 0 to 0.055) |
| 14 | 1 | finger sign (+1 or -1) |
| 15 | n_pins | pin index one-hot |

The ray is horizontal, along the pin's axis, cast from the pin's slot on the finger face (the
tip's front point at extension 0) across the open gap (2 x travel). Casting from the face,
not from the tip, means a tip already touching or pressed into the surface still sees it. The
rays only see the object (a collision-group mask). A ray that misses reports the far end of the
gap as its hit point, so the distance is then the free travel left to the far face.

The rays are the engine's (``Engine.cast_rays``: one ``rayTestBatch`` in PyBullet, about
100 us; ``mj_ray`` per pin in MuJoCo); compute features at policy steps.
"""

from __future__ import annotations

from typing import Any

import numpy as np

BASE_SIZE = 15


def per_pin_size(n_pins: int) -> int:
    """Values per pin: 3 + 3 + 3 + 3 + 1 + 1 + 1 + n_pins (47 for 32 pins)."""
    return BASE_SIZE + n_pins


def _rot(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of an xyzw quaternion."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def to_frame(points: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """World points (n, 3) expressed in the frame at ``pos``/``quat`` (xyzw)."""
    return (points - pos) @ _rot(quat)


def pin_geometry(engine: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slot faces (n, 3) and unit pin directions (n, 3) in the world, and extensions (n,),
    of the scene loaded in ``engine`` (a curate.sim.engines.Engine)."""
    ppos, pquat = engine.palm_pose()
    r = _rot(pquat)
    faces = engine.faces_palm @ r.T + ppos
    dirs = np.zeros_like(engine.faces_palm)
    dirs[:, 1] = -engine.signs
    dirs = dirs @ r.T
    return faces, dirs, engine.slot_extensions()


def cast_rays(engine: Any, faces: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hit points (n, 3) world and hit distances from the faces (n,) along ``dirs``.

    A miss gives the ray's end (the far finger face) and the full gap length.
    """
    return engine.cast_rays(faces, dirs, 2 * engine.travel_m)


def pin_features(engine: Any) -> np.ndarray:
    """(n_pins, 15 + n_pins) float32 feature matrix, rows in slot order (see the module doc)."""
    faces, dirs, ext = pin_geometry(engine)
    tips = faces + dirs * ext[:, None]
    hits, hit_dist = cast_rays(engine, faces, dirs)
    opos, oquat = engine.object_pose()
    n = len(faces)
    out = np.zeros((n, per_pin_size(n)), dtype=np.float64)
    out[:, 0:3] = tips
    out[:, 3:6] = to_frame(tips, opos, oquat)
    out[:, 6:9] = hits
    out[:, 9:12] = to_frame(hits, opos, oquat)
    out[:, 12] = hit_dist - ext
    out[:, 13] = ext
    out[:, 14] = engine.signs
    out[np.arange(n), BASE_SIZE + np.arange(n)] = 1.0
    return out.astype(np.float32)
