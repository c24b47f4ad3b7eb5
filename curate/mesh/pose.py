"""Orient-and-settle and scale-and-centre stages.

An object is turned to a random orientation (uniform on SO(3), from a generator seeded by the
recipe seed and the object id), brought to one of its quasi-static stable poses, and the pose
is confirmed by dropping the object's convex hull in PyBullet: an object that rolls or tips in
the drop is taken in the orientation it actually comes to rest in. That orientation is then
laid exactly flat on the stable hull face it rests on (found by a quasi-static topple walk, so
the COM ends over the face), scaled uniformly to the box size and centred.

Rotations here are (3, 3) or homogeneous (4, 4) float64 matrices acting on column vectors,
``x_new = R @ x``; a mesh is rotated about the origin of its own frame.
"""

from __future__ import annotations

import numpy as np
import trimesh

from curate.bullet import import_pybullet
from curate.errors import StageError

# Hulls above this many faces are coarsened for the stable-pose search only.
_POSE_MAX_FACES = 400
# Drops tried before the quasi-static face of the last one is taken as the rest.
_MAX_DROPS = 3


def random_orientation(rng: np.random.Generator) -> np.ndarray:
    """A rotation drawn uniformly on SO(3).

    A normalised 4-D Gaussian is uniform on the unit quaternion sphere, which covers SO(3)
    twice with the Haar measure.

    Returns:
        (4, 4) float64 homogeneous transform with zero translation.
    """
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    transform = np.eye(4)
    transform[:3, :3] = _quat_to_matrix(q)
    return transform


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion given as (w, x, y, z)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _matrix_to_xyzw(r: np.ndarray) -> list[float]:
    """PyBullet-order quaternion (x, y, z, w) of a (3, 3) rotation."""
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(r).as_quat()]


def _angle_deg(r: np.ndarray) -> float:
    """Rotation angle of a (3, 3) rotation, degrees."""
    c = (np.trace(r) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest (3, 3) rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite vectors: half turn about any axis perpendicular to a.
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * ((1 - c) / (s * s))


def _rotated(mesh: trimesh.Trimesh, r: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(
        vertices=mesh.vertices @ r.T, faces=mesh.faces, process=False, validate=False
    )


def _topple(hull: trimesh.Trimesh, com: np.ndarray) -> int:
    """The hull face a body comes to rest on, rolling quasi-statically from the face it now
    sits on (the one facing most nearly down).

    A face is stable when the COM projects inside it. Otherwise the body tips over the edge
    beyond which the projection lies, onto the face across it; tipping lowers the COM, so
    the walk cannot cycle and ends on a stable face.

    Args:
        hull: convex hull in the current orientation.
        com: (3,) centre of mass in the same frame.

    Returns:
        index of the stable face in ``hull.faces``.
    """
    faces = np.asarray(hull.faces)
    tri = np.asarray(hull.vertices)[faces]
    normals = np.asarray(hull.face_normals)
    neighbour: dict[tuple[int, int], int] = {}
    for (fa, fb), (a, b) in zip(hull.face_adjacency, hull.face_adjacency_edges):
        key = (min(a, b), max(a, b))
        neighbour[(fa, *key)] = int(fb)
        neighbour[(fb, *key)] = int(fa)
    face = int(np.argmax(normals @ np.array([0.0, 0.0, -1.0])))
    seen = {face}
    for _ in range(len(faces)):
        v0, v1, v2 = tri[face]
        n = normals[face]
        p = com - np.dot(com - v0, n) * n
        # Barycentric coordinates of the projection; the most negative names the tipping edge.
        area = np.dot(np.cross(v1 - v0, v2 - v0), n)
        w = (
            np.array(
                [
                    np.dot(np.cross(v1 - p, v2 - p), n),
                    np.dot(np.cross(v2 - p, v0 - p), n),
                    np.dot(np.cross(v0 - p, v1 - p), n),
                ]
            )
            / area
        )
        k = int(np.argmin(w))
        if w[k] >= -1e-9:
            return face
        a, b = faces[face][(k + 1) % 3], faces[face][(k + 2) % 3]
        nxt = neighbour.get((face, min(a, b), max(a, b)))
        if nxt is None or nxt in seen:
            return face  # only on a degenerate hull; the caller checks the margin
        seen.add(nxt)
        face = nxt
    return face


def _snap_to_stable_face(hull: trimesh.Trimesh, com: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation that lays the stable face found by :func:`_topple` exactly flat.

    Returns:
        ((3, 3) rotation, angle in degrees it turns by).
    """
    normal = np.asarray(hull.face_normals[_topple(hull, com)], dtype=np.float64)
    down = np.array([0.0, 0.0, -1.0])
    angle = float(np.degrees(np.arccos(np.clip(normal @ down, -1.0, 1.0))))
    return _align(normal, down), angle


def support_margin(mesh: trimesh.Trimesh, tol: float = 1e-3) -> float:
    """Signed distance of the COM's ground projection inside the support polygon.

    The support polygon is the 2-D convex hull of the hull vertices within ``tol`` times the
    largest extent of the lowest point (1e-3: 0.055 mm at 5.5 cm, enough to take in a flat
    face made of nearly coplanar triangles). Positive: the COM is over the polygon, so the
    pose is statically stable; zero or negative: it rests on an edge or point, or would tip.

    Args:
        mesh: a closed solid in its resting orientation (z up).
        tol: height band, as a fraction of the largest extent, that counts as touching.

    Returns:
        margin in the mesh's units (divide by the largest extent for a scale-free figure).
    """
    return _support_margin(np.asarray(mesh.convex_hull.vertices), np.asarray(mesh.center_mass), tol)


def _support_margin(hull_points: np.ndarray, com: np.ndarray, tol: float = 1e-3) -> float:
    from scipy.spatial import ConvexHull, QhullError

    size = float(np.ptp(hull_points, axis=0).max())
    low = hull_points[hull_points[:, 2] <= hull_points[:, 2].min() + tol * size][:, :2]
    c = com[:2]
    if len(low) < 3:
        return -float(np.min(np.linalg.norm(low - c, axis=1)))
    try:
        poly = ConvexHull(low)
    except QhullError:
        return 0.0  # collinear contact points: a line contact
    # Each facet equation is n . p + d <= 0 inside, with unit n: -max is the inner distance.
    return float(-np.max(poly.equations[:, :2] @ c + poly.equations[:, 2]))


def _pose_proxy(hull: trimesh.Trimesh) -> trimesh.Trimesh:
    """The hull, coarsened to at most ``_POSE_MAX_FACES`` faces for the stable-pose search.

    ``compute_stable_poses`` walks a toppling graph in Python and costs seconds on a hull of
    thousands of faces (a 16k-face scan). The drop and the face snap use the full hull, so
    the proxy only picks which side the object starts on.
    """
    import manifold3d

    if len(hull.faces) <= _POSE_MAX_FACES:
        return hull
    size = float(np.ptp(hull.vertices, axis=0).max())
    solid = manifold3d.Manifold.hull_points(np.asarray(hull.vertices, dtype=np.float64))
    proxy = hull
    for tol in (0.002, 0.005, 0.01, 0.02, 0.05):
        pts = np.asarray(solid.simplify(tol * size).to_mesh64().vert_properties)[:, :3]
        if len(pts) < 4:
            break
        proxy = trimesh.convex.convex_hull(pts)
        if len(proxy.faces) <= _POSE_MAX_FACES:
            break
    return proxy


def _settle(
    hull_points: np.ndarray,
    com: np.ndarray,
    inertia_per_kg: np.ndarray,
    box_size_m: float,
    settle_s: float,
    friction: float,
) -> tuple[np.ndarray, float, int, bool]:
    """Drop a convex hull, scaled to ``box_size_m``, on a plane in PyBullet DIRECT.

    The body carries the solid's COM and inertia, not the hull's: a concave object tips about
    its real centre of mass.

    Args:
        hull_points: (k, 3) hull vertices in the current orientation, mesh units.
        com: (3,) the solid's centre of mass, mesh units.
        inertia_per_kg: (3, 3) inertia about the COM per unit mass, mesh units squared.

    Returns:
        (rotation (3, 3) from the current frame to the settled one, xy drift of the COM in
        metres, simulation steps taken, whether it came to rest).
    """
    p = import_pybullet()
    scale = box_size_m / float(np.ptp(hull_points, axis=0).max())
    mass = 0.05
    moments, axes = np.linalg.eigh(inertia_per_kg * scale * scale * mass)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    # Body frame = principal frame at the COM, so PyBullet's diagonal inertia is exact.
    local = (hull_points - com) * scale @ axes
    lowest = float((hull_points[:, 2] - com[2]).min()) * scale
    start = np.array([0.0, 0.0, -lowest + 1e-4 * box_size_m])

    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        p.setTimeStep(1.0 / 240.0, physicsClientId=client)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
        ground = p.createMultiBody(0, plane, physicsClientId=client)
        shape = p.createCollisionShape(p.GEOM_MESH, vertices=local.tolist(), physicsClientId=client)
        body = p.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=shape,
            basePosition=start.tolist(),
            baseOrientation=_matrix_to_xyzw(axes),
            physicsClientId=client,
        )
        p.changeDynamics(
            body,
            -1,
            localInertiaDiagonal=np.maximum(moments, 1e-12).tolist(),
            lateralFriction=friction,
            rollingFriction=0.0,
            spinningFriction=0.0,
            physicsClientId=client,
        )
        p.changeDynamics(ground, -1, lateralFriction=friction, physicsClientId=client)
        max_steps = int(round(settle_s * 240))
        min_steps = 60  # a quarter second before the rest test, so the drop has landed
        steps = still = 0
        rest_speed = 2e-3 * box_size_m / 0.055
        while steps < max_steps:
            for _ in range(12):
                p.stepSimulation(physicsClientId=client)
            steps += 12
            lin, ang = p.getBaseVelocity(body, physicsClientId=client)
            still = (
                still + 1 if np.linalg.norm(lin) < rest_speed and np.linalg.norm(ang) < 0.02 else 0
            )
            if steps >= min_steps and still >= 3:
                break
        pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    finally:
        p.disconnect(physicsClientId=client)
    final = np.asarray(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    drift = float(np.linalg.norm(np.asarray(pos[:2]) - start[:2]))
    return final @ axes.T, drift, steps, still >= 3


def orient_and_settle(
    mesh: trimesh.Trimesh,
    rng: np.random.Generator,
    box_size_m: float,
    min_probability: float = 0.0,
    settle_s: float = 1.5,
    friction: float = 0.5,
) -> tuple[trimesh.Trimesh, dict]:
    """Turn a solid to a random orientation and bring it to a stable resting pose on z = 0.

    1. Rotate by :func:`random_orientation` (``rng``).
    2. Stable poses of that orientation with ``trimesh.poses.compute_stable_poses`` (default
       settings, the solid's own COM; on a hull of more than 400 faces, a coarsened hull).
    3. Draw one with ``rng``, weighted by quasi-static probability, among those with at least
       ``min_probability`` (all poses if none qualify).
    4. Drop the convex hull, scaled to ``box_size_m``, in a fresh PyBullet DIRECT client,
       then lay flat the stable hull face it settled on (a quasi-static topple walk from the
       face facing down, so the COM ends over the face); drop again, at most three times in
       all, while it has not come to rest.

    Args:
        mesh: a valid closed solid (the repair stage's output), vertices (n, 3) float64.
        rng: generator seeded for this object; the only source of randomness.
        box_size_m: size the drop is simulated at (the object's final size).
        min_probability: stable poses below this probability are not drawn.
        settle_s: longest simulated drop, seconds (it stops early once at rest).
        friction: lateral friction of object and ground in the drop.

    Returns:
        (mesh, info): the mesh rotated into its resting orientation about its own origin
        (unscaled, not centred); info has ``stable_pose_index``, ``stable_pose_probability``,
        ``n_stable_poses``, ``settle_drift_m``, ``settle_rotation_deg`` (how far the drop turned
        it from the drawn pose), ``snap_deg`` (last lay-flat turn), ``settle_steps``,
        ``settle_drops``, ``settle_at_rest`` (false: still rocking after the last drop, so the
        quasi-static face it was rolling to is used), ``support_margin_ratio``
        (COM inside the support polygon, over the largest extent) and ``rotation`` (3x3
        list, source frame -> resting frame).

    Raises:
        StageError: ("orient", reason) when the mesh has no volume, stable poses cannot be
            found, or no pose keeps the COM over its support.
    """
    with np.errstate(divide="ignore", invalid="ignore"):  # zero volume is reported below
        props = trimesh.triangles.mass_properties(mesh.triangles, density=1.0)
    volume = float(props.volume)
    if not np.isfinite(volume) or volume <= 0:
        raise StageError("orient", f"mesh volume is {volume:.3g}; orient needs a closed solid")
    com = np.asarray(props.center_mass, dtype=np.float64)
    inertia_per_kg = np.asarray(props.inertia, dtype=np.float64) / volume
    try:
        hull = mesh.convex_hull
    except Exception as e:  # qhull errors on flat or degenerate point sets
        raise StageError("orient", f"convex hull failed ({type(e).__name__}: {e})") from e

    r0 = random_orientation(rng)[:3, :3]
    try:
        proxy = _pose_proxy(_rotated(hull, r0))
        # Sliver hull triangles divide by zero in its barycentric test; the result is unaffected.
        with np.errstate(divide="ignore", invalid="ignore"):
            transforms, probs = trimesh.poses.compute_stable_poses(
                proxy, center_mass=r0 @ com, seed=0
            )
    except Exception as e:  # qhull and linear-algebra failures on degenerate hulls
        raise StageError("orient", f"stable-pose analysis failed ({type(e).__name__}: {e})") from e
    if len(transforms) == 0:
        raise StageError("orient", "no stable pose found")
    probs = np.asarray(probs, dtype=np.float64)
    allowed = probs >= min_probability
    if not allowed.any():
        allowed[:] = True
    weights = np.where(allowed, probs, 0.0)
    weights = weights / weights.sum() if weights.sum() > 0 else allowed / allowed.sum()
    index = int(rng.choice(len(probs), p=weights))
    r_pose = np.asarray(transforms[index])[:3, :3] @ r0

    hull_v = np.asarray(hull.vertices, dtype=np.float64)

    def snapped(r: np.ndarray) -> tuple[np.ndarray, float, float]:
        r_snap, deg = _snap_to_stable_face(_rotated(hull, r), r @ com)
        out = r_snap @ r
        # Re-orthonormalise: products of float rotations drift from SO(3) by ~1e-16 each.
        u, _, vt = np.linalg.svd(out)
        out = u @ vt
        rest = hull_v @ out.T
        # Over the largest side of the resting box: the length scale_and_centre normalises.
        return out, deg, _support_margin(rest, out @ com) / float(np.ptp(rest, axis=0).max())

    # Each drop ends with the body laid on the stable face it was rolling towards. One still
    # rocking when the drop ends (a curved bottom with no rolling friction) is dropped again
    # from there; after the last drop the quasi-static face stands.
    current, drift, steps, drops, at_rest = r_pose, 0.0, 0, 0, False
    while drops < _MAX_DROPS and not at_rest:
        drops += 1
        r_settle, d, n, at_rest = _settle(
            hull_v @ current.T,
            current @ com,
            current @ inertia_per_kg @ current.T,
            box_size_m,
            settle_s,
            friction,
        )
        drift, steps = drift + d, steps + n
        current, snap_deg, margin = snapped(r_settle @ current)
    total = current
    if margin < 0:
        raise StageError(
            "orient",
            f"no statically stable resting pose (COM {-margin:.3g} of the size outside the support)",
        )

    info = {
        "stable_pose_index": index,
        "stable_pose_probability": float(probs[index]),
        "n_stable_poses": int(len(probs)),
        "settle_drift_m": drift,
        "settle_rotation_deg": _angle_deg(total @ r_pose.T),
        "snap_deg": float(snap_deg),
        "settle_steps": int(steps),
        "settle_drops": int(drops),
        "settle_at_rest": bool(at_rest),
        "support_margin_ratio": margin,
        # Entries that are zero up to round-off are written as 0 for a readable manifest.
        "rotation": np.where(np.abs(total) < 1e-15, 0.0, total).tolist(),
    }
    return _rotated(mesh, total), info


def scale_and_centre(
    mesh: trimesh.Trimesh, box_size_m: float
) -> tuple[trimesh.Trimesh, float, np.ndarray]:
    """Scale uniformly so the largest side of the axis-aligned box is ``box_size_m``, then
    centre the box in x and y at 0 with the lowest point at z = 0.

    Args:
        mesh: vertices (n, 3) float64 in metres, in the resting orientation.
        box_size_m: target largest side, metres.

    Returns:
        (mesh, scale_factor, translation (3,) float64), with ``new = scale * old + translation``.

    Raises:
        StageError: ("scale", reason) for a mesh with no extent or a non-positive box size.
    """
    if not box_size_m > 0:
        raise StageError("scale", f"box_size_m must be positive, got {box_size_m}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = float((hi - lo).max())
    if not (np.isfinite(size) and size > 0):
        raise StageError("scale", f"mesh has no extent (largest side {size})")
    scale = box_size_m / size
    lo, hi = lo * scale, hi * scale
    translation = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    out = trimesh.Trimesh(
        vertices=v * scale + translation, faces=mesh.faces, process=False, validate=False
    )
    return out, float(scale), translation
