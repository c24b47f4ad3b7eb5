"""Exact and near-duplicate detection over built objects.

Exact duplicates share the sha256 of their source file; one is kept. Near-duplicates (the same
physical object scanned by YCB and BigBIRD, or a rotated or rescaled copy) are found in two
steps on the normalised point clouds:

1. a rotation- and scale-invariant shape descriptor (histograms of pairwise distances, the
   D2 shape distribution, and of distances to the centroid, both in units of the cloud's RMS
   radius) picks candidate pairs whose total-variation distance is small;
2. each candidate is confirmed by aligning the two clouds (principal axes, then ICP): their
   symmetric point-to-plane chamfer distance, as a fraction of the box size, must be small,
   and so must their 99th-percentile point-to-point distance relative to the point spacing
   (the mean alone misses a part that one shape has and the other lacks: two different
   assemblies of boxes agree on average, since their faces lie on shared planes).

Confirmed pairs are joined into groups (connected components); a group is named by its
smallest member id.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from typing import Any

import numpy as np

D2_BINS = 32
D2_RANGE = 4.0
"""Pairwise distances in RMS radii are histogrammed over [0, D2_RANGE]; longer ones fall in
the last bin (a 10:1 rod reaches about 3.4)."""
D2_MAX_POINTS = 1024
"""Most points used for the pairwise-distance histogram, whose cost is quadratic (20-40 ms at
1024). Halving to 512 raised the descriptor distance of resampled copies from 0.019 to 0.029,
too close to the 0.04 candidate threshold, so the default 1024-point clouds are used whole."""
RADIAL_BINS = 16
RADIAL_RANGE = 2.5
ICP_STARTS_KEPT = 3
ICP_ITERATIONS = 25


def exact_groups(entries: Iterable[dict[str, Any]]) -> dict[str, list[str]]:
    """Source sha256 -> ids sharing it, for every hash held by two or more entries (ids sorted)."""
    by_hash: dict[str, list[str]] = {}
    for e in entries:
        h = (e.get("source") or {}).get("sha256")
        part = e.get("part")
        if h and part:  # the parts of one file share its hash but are different objects
            h = f"{h}#{part['index']}"
        if h:
            by_hash.setdefault(h, []).append(e["id"])
    return {h: sorted(ids) for h, ids in sorted(by_hash.items()) if len(ids) > 1}


def normalise_cloud(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre on the centroid and divide by the RMS radius: (points (n, 3), rms radius)."""
    p = np.asarray(points, dtype=np.float64)
    p = p - p.mean(axis=0)
    rms = float(np.sqrt((p * p).sum(axis=1).mean()))
    if rms <= 0:
        raise ValueError("point cloud has no extent")
    return p / rms, rms


def shape_descriptor(points: np.ndarray) -> np.ndarray:
    """Rotation-, translation- and scale-invariant descriptor of a cloud ``points: (n, 3)``.

    Returns:
        (D2_BINS + RADIAL_BINS,) float64, summing to 1: half the weight on the D2 histogram,
        half on the radial one, so the total-variation distance between two is in [0, 1].
    """
    from scipy.spatial.distance import pdist

    p, _ = normalise_cloud(points)
    # every k-th point of a larger cloud: a farthest-point cloud stays even
    step = max(1, len(p) // D2_MAX_POINTS)
    h_d2 = _uniform_histogram(pdist(p[::step]), D2_BINS, D2_RANGE)
    h_r = _uniform_histogram(np.linalg.norm(p, axis=1), RADIAL_BINS, RADIAL_RANGE)
    return np.concatenate([0.5 * h_d2 / h_d2.sum(), 0.5 * h_r / h_r.sum()])


def _uniform_histogram(values: np.ndarray, bins: int, top: float) -> np.ndarray:
    """Counts of ``values`` in ``bins`` equal bins over [0, top], the last bin taking everything
    above (np.histogram is 4x slower on the 0.5 M pairwise distances of a 1024-point cloud)."""
    idx = np.minimum((values * (bins / top)).astype(np.int64), bins - 1)
    return np.bincount(idx, minlength=bins).astype(np.float64)


def descriptor_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Total-variation distance between two descriptors (0 = identical, 1 = disjoint)."""
    return float(0.5 * np.abs(a - b).sum())


def _proper_axis_rotations() -> np.ndarray:
    """The 24 rotations that map coordinate axes onto coordinate axes: (24, 3, 3)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.asarray(out)


_AXIS_ROTATIONS = _proper_axis_rotations()


def _principal_frame(p: np.ndarray) -> np.ndarray:
    """Rows = principal axes of a centred cloud, largest variance first, right-handed."""
    _, vecs = np.linalg.eigh(p.T @ p)
    axes = vecs[:, ::-1].T
    if np.linalg.det(axes) < 0:
        axes[2] *= -1
    return axes


def _best_fit_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotation R minimising |R src - dst| for matched rows (Kabsch, no reflection)."""
    u, _, vt = np.linalg.svd(src.T @ dst)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return (u @ np.diag([1.0, 1.0, d]) @ vt).T


def _plane_step(src: np.ndarray, dst: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One linearised point-to-plane step: (R, t) reducing sum(((R src + t - dst) . n)^2).

    Point-to-point ICP slides slowly along flat faces (a resampled cube kept 1-2% of an RMS
    radius of error); the point-to-plane step removes that sliding in a few iterations.
    """
    a = np.hstack([np.cross(src, normals), normals])  # (n, 6)
    b = -np.einsum("ij,ij->i", src - dst, normals)
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    w, t = x[:3], x[3:]
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3), t
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)
    return r, t


def _distances(a: np.ndarray, na: np.ndarray | None, b: np.ndarray, nb: np.ndarray | None,
               tree_a: Any, tree_b: Any) -> tuple[float, float]:
    """(symmetric mean distance, point-to-plane when normals are given; the larger of the two
    directions' 99th-percentile point-to-point distance) between two aligned clouds."""
    da, ia = tree_b.query(a)
    db, ib = tree_a.query(b)
    h99 = float(max(np.percentile(da, 99), np.percentile(db, 99)))
    if na is not None and nb is not None:
        da = np.abs(np.einsum("ij,ij->i", a - b[ia], nb[ia]))
        db = np.abs(np.einsum("ij,ij->i", b - a[ib], na[ib]))
    return float(0.5 * (da.mean() + db.mean())), h99


def compare_clouds(
    a: np.ndarray, b: np.ndarray, normals_a: np.ndarray | None = None, normals_b: np.ndarray | None = None
) -> dict[str, Any]:
    """Distances between two clouds after the best rigid alignment of ``b`` onto ``a``, each
    scaled to unit RMS radius first (so a rescaled copy scores 0).

    The alignment tries the 24 axis-to-axis rotations between the principal frames (principal
    axes alone are ambiguous for symmetric shapes), refines the best few by ICP (point-to-plane
    when normals are given), and keeps the one with the smallest chamfer.

    Args:
        a, b: (n, 3) and (m, 3) float clouds.
        normals_a, normals_b: optional unit normals of the same shapes.

    Returns:
        ``chamfer``: symmetric mean distance (point-to-plane with normals), RMS radii;
        ``hausdorff99``: 99th-percentile point-to-point distance, RMS radii: a part one shape
        has and the other lacks shows here even when the mean is small;
        ``spacing``: mean nearest-neighbour distance within the clouds, RMS radii, the scale
        of pure sampling error;
        ``rotation``: (3, 3) applied to normalised ``b``.
    """
    from scipy.spatial import cKDTree

    pa, _ = normalise_cloud(a)
    pb, _ = normalise_cloud(b)
    na = None if normals_a is None else np.asarray(normals_a, dtype=np.float64)
    nb = None if normals_b is None else np.asarray(normals_b, dtype=np.float64)
    fa, fb = _principal_frame(pa), _principal_frame(pb)
    tree_a, tree_b0 = cKDTree(pa), cKDTree(pb)
    spacing = 0.5 * float(tree_a.query(pa, k=2)[0][:, 1].mean() + tree_b0.query(pb, k=2)[0][:, 1].mean())
    starts = []
    for q in _AXIS_ROTATIONS:
        r = fa.T @ q @ fb
        d, _ = tree_a.query(pb @ r.T)
        starts.append((float(d.mean()), r))
    starts.sort(key=lambda s: s[0])
    best: dict[str, Any] = {"chamfer": np.inf}
    for _, r in starts[:ICP_STARTS_KEPT]:
        t = np.zeros(3)
        for _ in range(ICP_ITERATIONS):
            pr = pb @ r.T + t
            _, idx = tree_a.query(pr)
            if na is not None:
                step, dt = _plane_step(pr, pa[idx], na[idx])
            else:
                step, dt = _best_fit_rotation(pr, pa[idx]), np.zeros(3)
            r, t = step @ r, step @ t + dt
            if np.allclose(step, np.eye(3), atol=1e-7) and np.abs(dt).max() < 1e-7:
                break
        pr = pb @ r.T + t
        nr = None if nb is None else nb @ r.T
        c, h99 = _distances(pa, na, pr, nr, tree_a, cKDTree(pr))
        if c < best["chamfer"]:
            best = {"chamfer": c, "hausdorff99": h99, "spacing": spacing, "rotation": r}
    return best


class _UnionFind:
    def __init__(self, items: Iterable[str]):
        self.parent = {i: i for i in items}

    def find(self, x: str) -> str:
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a: str, b: str) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            # the smaller id is the root, so a group's name never depends on the order of unions
            lo, hi = sorted((ra, rb))
            self.parent[hi] = lo


def with_part_groups(entries: Iterable[dict[str, Any]], groups: dict[str, str]) -> dict[str, str]:
    """``groups`` (id -> group name) with the parts of each split mesh joined into one group.

    The parts of one print plate (entries with ``part.of``, see docs/manifest.md) came from one
    file, so they must land in one split; a part that is also a near-duplicate of another
    object joins that object's group too. Group names are the smallest member id.
    """
    entries = list(entries)
    ids = [e["id"] for e in entries]
    uf = _UnionFind(ids)
    for i, g in groups.items():
        if i in uf.parent and g in uf.parent:
            uf.union(i, g)
    first: dict[str, str] = {}
    for e in entries:
        src = (e.get("part") or {}).get("of")
        if src:
            uf.union(first.setdefault(src, e["id"]), e["id"])
    roots = {i: uf.find(i) for i in ids}
    sizes: dict[str, int] = {}
    for r in roots.values():
        sizes[r] = sizes.get(r, 0) + 1
    return {i: r for i, r in roots.items() if sizes[r] > 1}


def near_duplicate_groups(
    clouds: dict[str, tuple[np.ndarray, np.ndarray | None]],
    descriptor_threshold: float,
    chamfer_threshold: float,
    rms_to_box: dict[str, float] | None = None,
    hausdorff_ratio: float = 1.3,
) -> tuple[dict[str, str], list[dict[str, Any]]]:
    """Group near-duplicates.

    Args:
        clouds: id -> (points (n, 3), normals (n, 3) or None), in the object frame.
        descriptor_threshold: largest descriptor distance of a candidate pair.
        chamfer_threshold: largest aligned chamfer, as a fraction of the box size, to confirm.
        hausdorff_ratio: largest 99th-percentile point distance over the point spacing, to
            confirm (both tests must pass).
        rms_to_box: id -> RMS radius of the cloud over the box size; the chamfer (in RMS radii)
            is converted with the mean of the pair's two values. Missing ids use the cloud's own
            RMS radius over its largest extent.

    Returns:
        (id -> group name for every id in a group of two or more, the checked pairs as
        ``{a, b, descriptor_distance, chamfer, hausdorff_ratio, confirmed}`` sorted by (a, b)).
    """
    ids = sorted(clouds)
    desc = {i: shape_descriptor(clouds[i][0]) for i in ids}
    ratio = dict(rms_to_box or {})
    for i in ids:
        if i not in ratio:
            p = np.asarray(clouds[i][0], dtype=np.float64)
            _, rms = normalise_cloud(p)
            ratio[i] = rms / float(np.ptp(p, axis=0).max())
    checked = []
    uf = _UnionFind(ids)
    if len(ids) > 1:
        mat = np.stack([desc[i] for i in ids])
        for k, i in enumerate(ids[:-1]):
            dists = 0.5 * np.abs(mat[k + 1:] - mat[k]).sum(axis=1)
            for off in np.nonzero(dists <= descriptor_threshold)[0]:
                j = ids[k + 1 + int(off)]
                (pa, na), (pb, nb) = clouds[i], clouds[j]
                cmp = compare_clouds(pa, pb, na, nb)
                c = cmp["chamfer"] * 0.5 * (ratio[i] + ratio[j])
                h = cmp["hausdorff99"] / cmp["spacing"] if cmp["spacing"] > 0 else np.inf
                ok = c <= chamfer_threshold and h <= hausdorff_ratio
                checked.append({"a": i, "b": j, "descriptor_distance": float(dists[off]),
                                "chamfer": float(c), "hausdorff_ratio": float(h), "confirmed": bool(ok)})
                if ok:
                    uf.union(i, j)
    roots = {i: uf.find(i) for i in ids}
    sizes: dict[str, int] = {}
    for r in roots.values():
        sizes[r] = sizes.get(r, 0) + 1
    groups = {i: r for i, r in roots.items() if sizes[r] > 1}
    return groups, checked
