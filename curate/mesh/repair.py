"""Repair stage: turn a loaded triangle soup into a valid closed solid, or say why not.

A *valid solid* here is a mesh where every edge is shared by exactly two faces with opposite
directions (watertight, consistently wound), each outer body has positive volume, and a body
nested inside another (a cavity) has negative volume. Mass, inertia and CoACD all need this.

The cheap path (merge, clean, orient, fill small holes) fixes most real meshes in a few ms.
What it cannot fix goes to a robust fallback, and the object is flagged ``remeshed``:

- ``manifold``: weld cracks with a growing tolerance (up to 0.1% of the size), then let
  manifold3d merge open edges. Keeps the original triangles where it works.
- ``voxel``: voxelise the surface, fill the inside, marching cubes, then manifold3d
  simplification. Always closed; loses detail below the voxel size and thickens open shells.

Separate closed bodies whose boxes overlap are unioned with manifold3d on the cheap path too,
so interpenetrating parts do not count their shared volume twice in the mass integrals.

Before anything else, pieces are grouped into parts (pieces whose convex hulls come within
``touch_tolerance`` of each other touch or interlock); parts under ``fragment_share`` of the
whole are dropped as stray fragments, and several large parts follow ``parts`` (split, largest,
keep, reject). Scaling comes later, so it is fitted to the object, not to its fragments.

Winding is made consistent here with array operations and one BFS order rather than trimesh's
``fix_winding``, which walks face pairs in Python (0.9 s CPU on a 16k-face YCB scan with 2%
of its faces flipped, against about 30 ms here, edge grouping included).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import trimesh

from curate.config import RepairConfig
from curate.errors import StageError

log = logging.getLogger(__name__)

_FALLBACKS = ("manifold", "voxel", "none")
_PARTS = ("split", "largest", "keep", "reject")
# Most bodies tested pairwise for nesting; past this the O(n^2) containment test is skipped
# and every body is taken as an outer one (a cavity among hundreds of shells is not found).
_MAX_NESTING_BODIES = 64


# ---------------------------------------------------------------------------------------
# small array helpers


def _clean(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Merge coincident vertices; drop degenerate, duplicate and unused parts.

    Returns (vertices (n, 3), faces (m, 3), degenerate faces dropped, duplicate faces dropped).
    """
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
    # Loaded meshes carry no visuals, so this merges purely by position: UV and normal
    # seams (split vertices at the same point) close up.
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    f = mesh.faces
    v = mesh.vertices
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    scale = float(np.ptp(v, axis=0).max()) if len(v) else 0.0
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    # Area relative to the part size: slivers below 1e-12 of the box carry no volume and
    # break normals.
    degenerate = repeated | (area2 <= 1e-12 * scale * scale)
    f = f[~degenerate]
    # Duplicate faces, including the same triangle wound both ways (two-sided sheets).
    _, first = _unique_rows(np.sort(f, axis=1), return_index=True)
    first = np.sort(first)
    n_dup = len(f) - len(first)
    f = f[first]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f], int(degenerate.sum()), int(n_dup)


def _unique_rows(rows: np.ndarray, **kwargs):
    """``np.unique(rows, axis=0, ...)`` for small non-negative int rows, via one int64 key per
    row: ten times faster than the structured sort ``axis=0`` does."""
    base = int(rows.max()) + 1 if rows.size else 1
    if base ** rows.shape[1] >= 2**62:
        return np.unique(rows, axis=0, **kwargs)
    key = np.zeros(len(rows), dtype=np.int64)
    for k in range(rows.shape[1]):
        key = key * base + rows[:, k]
    return np.unique(key, **kwargs)


def _edges(faces: np.ndarray) -> np.ndarray:
    """Directed edges (3m, 2), edge k of face i at row 3 i + k."""
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def _edge_groups(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inverse (3m,) id of each directed edge's undirected edge, count per undirected edge)."""
    e = np.sort(_edges(faces), axis=1)
    _, inverse, counts = _unique_rows(e, return_inverse=True, return_counts=True)
    return inverse.ravel(), counts


def _manifold_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face pairs across manifold edges (shared by exactly two faces).

    Returns (pairs (k, 2) face indices, same (k,) bool: the two faces run the shared edge in
    the same direction, i.e. one of them is wound the wrong way, counts (e,) faces per
    undirected edge).
    """
    inverse, counts = _edge_groups(faces)
    directed = _edges(faces)
    keep = counts[inverse] == 2
    rows = np.nonzero(keep)[0]
    order = np.argsort(inverse[rows], kind="stable")
    rows = rows[order].reshape(-1, 2)
    pairs = rows // 3
    same = directed[rows[:, 0], 0] == directed[rows[:, 1], 0]
    return pairs, same, counts


def _components(n_faces: int, pairs: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected bodies over manifold-edge adjacency: (count, label per face (m,))."""
    graph = scipy.sparse.coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n_faces, n_faces)
    )
    return scipy.sparse.csgraph.connected_components(graph, directed=False)


def _fix_winding(
    faces: np.ndarray, pairs: np.ndarray, same: np.ndarray, labels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Flip faces so neighbours agree: a BFS spanning tree per body fixes each face's flip
    from its parent's. Non-orientable bodies stay inconsistent and are caught by the check."""
    n = len(faces)
    flip = np.zeros(n, dtype=bool)
    if not same.any():
        return faces, flip
    graph = scipy.sparse.coo_matrix(
        (same.astype(np.int8) + 1, (pairs[:, 0], pairs[:, 1])), shape=(n, n)
    ).tocsr()
    graph = graph + graph.T  # weight 2: flip relative to parent, 1: keep
    seen = np.zeros(n, dtype=bool)
    for label in range(labels.max() + 1):
        start = int(np.argmax(labels == label))
        if seen[start]:
            continue
        order, pred = scipy.sparse.csgraph.breadth_first_order(graph, start, directed=False)
        seen[order] = True
        child = order[1:]
        parent = pred[child]
        rel = np.asarray(graph[parent, child]).ravel() == 2
        # BFS order guarantees a parent's flip is known before its children's.
        for c, p, r in zip(child.tolist(), parent.tolist(), rel.tolist()):
            flip[c] = flip[p] ^ r
    out = faces.copy()
    out[flip] = out[flip][:, ::-1]
    return out, flip


def _signed_volumes(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n: int
) -> np.ndarray:
    """Signed volume of each body (n,) by the divergence theorem (exact for closed bodies)."""
    tri = vertices[faces]
    centre = vertices.mean(axis=0)  # subtract to keep the triple products well conditioned
    a, b, c = tri[:, 0] - centre, tri[:, 1] - centre, tri[:, 2] - centre
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    return np.bincount(labels, weights=vol, minlength=n)


def _fill_holes(
    vertices: np.ndarray, faces: np.ndarray, max_edges: int
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Close boundary loops of at most ``max_edges`` edges with a fan from their centroid.

    Needs consistent winding: a boundary edge a->b gets the fill triangle (b, a, centre), so
    the new faces agree with the old. Loops through a vertex with two open edges leaving it
    are ambiguous and left alone.

    Returns (vertices, faces, holes filled, holes left open).
    """
    inverse, counts = _edge_groups(faces)
    directed = _edges(faces)
    boundary = directed[counts[inverse] == 1]
    if len(boundary) == 0:
        return vertices, faces, 0, 0
    out_degree = np.bincount(boundary[:, 0], minlength=len(vertices))
    nxt = {int(a): int(b) for a, b in boundary}
    visited: set[int] = set()
    new_vertices: list[np.ndarray] = []
    new_faces: list[np.ndarray] = []
    filled = unfilled = 0
    n_v = len(vertices)
    for a0 in nxt:
        if a0 in visited:
            continue
        loop = [a0]
        visited.add(a0)
        ok = out_degree[a0] == 1
        cur = nxt[a0]
        while cur != a0:
            if cur in visited or cur not in nxt:
                ok = False
                break
            visited.add(cur)
            ok = ok and out_degree[cur] == 1
            loop.append(cur)
            cur = nxt[cur]
        if not ok or len(loop) < 3 or len(loop) > max_edges:
            unfilled += 1
            continue
        ring = np.asarray(loop, dtype=np.int64)
        if len(ring) == 3:
            new_faces.append(ring[::-1][None, :])
        else:
            centre = n_v + len(new_vertices)
            new_vertices.append(vertices[ring].mean(axis=0))
            nxt_ring = np.roll(ring, -1)
            new_faces.append(np.column_stack([nxt_ring, ring, np.full(len(ring), centre)]))
        filled += 1
    if not new_faces:
        return vertices, faces, 0, unfilled
    if new_vertices:
        vertices = np.vstack([vertices, np.asarray(new_vertices)])
    return vertices, np.vstack([faces, *new_faces]), filled, unfilled


def _body_boxes(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box of each body: (lo (n, 3), hi (n, 3))."""
    tri = vertices[faces]
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, labels, tri.min(axis=1))
    np.maximum.at(hi, labels, tri.max(axis=1))
    return lo, hi


def _nesting_depth(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n: int
) -> np.ndarray:
    """How many other closed bodies contain each body (n,), tested at one vertex per body."""
    depth = np.zeros(n, dtype=np.int64)
    if n < 2 or n > _MAX_NESTING_BODIES:
        return depth
    body_faces = [faces[labels == i] for i in range(n)]
    lo, hi = _body_boxes(vertices, faces, labels, n)
    probe = np.array([vertices[f[0, 0]] for f in body_faces])
    for j in range(n):
        inside = np.nonzero(np.all(lo >= lo[j], axis=1) & np.all(hi <= hi[j], axis=1))[0]
        inside = inside[inside != j]
        if len(inside) == 0:
            continue
        outer = trimesh.Trimesh(vertices=vertices, faces=body_faces[j], process=False)
        # Rays grazing sliver triangles divide by zero inside trimesh; those hits are dropped.
        with np.errstate(divide="ignore", invalid="ignore"):
            depth[inside] += _contains(outer, probe[inside]).astype(np.int64)
    return depth


# Ray directions for the inside test, tried in order for the points an earlier one left
# undecided: fixed, so the same mesh always nests the same way.
_RAY_DIRECTIONS = (
    (0.4395064455, 0.617598629942, 0.652231566745),
    (-0.7071067812, 0.3015113446, 0.6396021491),
    (0.2672612419, -0.8017837257, 0.5345224838),
)


def _contains(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Which of ``points (k, 3)`` lie inside the closed ``mesh``, as ``(k,)`` bool.

    trimesh's ``contains`` casts a ray both ways and retries the points whose two rays disagree
    in a direction drawn from an unseeded generator, so a mesh with such a point could nest,
    and repair, differently from run to run (suspected on random_urdfs/507; six runs here gave
    the same bytes). This is the same parity test with fixed directions; a point still
    undecided after the last one counts as outside.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    result = np.zeros(len(pts), dtype=bool)
    todo = np.arange(len(pts))
    for d in _RAY_DIRECTIONS:
        if len(todo) == 0:
            break
        direction = np.tile(np.asarray(d), (len(todo), 1))
        _, index_ray, _ = mesh.ray.intersects_location(
            np.vstack([pts[todo], pts[todo]]), np.vstack([direction, -direction]), multiple_hits=True
        )
        hits = np.bincount(index_ray, minlength=2 * len(todo)).reshape(2, -1)
        odd = hits % 2 == 1
        agree = odd[0] == odd[1]
        free = (hits == 0).any(axis=0)  # a ray that meets nothing: outside
        result[todo[agree]] = odd[0][agree]
        todo = todo[~agree & ~free]
    return result


def _weld(vertices: np.ndarray, faces: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (clusters by distance, not by rounding)."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(vertices).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return vertices, faces
    n = len(vertices)
    graph = scipy.sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = scipy.sparse.csgraph.connected_components(graph, directed=False)
    # Each cluster keeps its lowest-index vertex, so the result does not depend on set order.
    rep = np.full(label.max() + 1, n, dtype=np.int64)
    np.minimum.at(rep, label, np.arange(n))
    return vertices, rep[label][faces]


# ---------------------------------------------------------------------------------------
# the cheap path


class _Attempt:
    """Result of orienting and checking one candidate mesh."""

    def __init__(
        self, vertices: np.ndarray, faces: np.ndarray, max_hole_edges: int, clean: bool = True
    ):
        if clean:
            v, f, self.degenerate, self.duplicate = _clean(vertices, faces)
        else:
            # Input already cleaned, or manifold3d output: a valid 2-manifold by index that may
            # keep distinct vertices at one position (pinches), which a merge would break.
            v, f, self.degenerate, self.duplicate = vertices, faces, 0, 0
        if len(f) < 4:
            self.vertices, self.faces = v, f
            self.n_bodies, self.holes_filled, self.holes_open = 0, 0, 0
            self.valid, self.problem = False, f"only {len(f)} non-degenerate faces"
            return
        pairs, same, counts = _manifold_pairs(f)
        n, labels = _components(len(f), pairs)
        self.watertight_in = bool((counts == 2).all())
        self.components_in = int(n)
        f, flip = _fix_winding(f, pairs, same, labels)
        self._n_in = len(f)  # fill faces come after these
        self.holes_filled = self.holes_open = 0
        if (counts == 1).any():
            v, f, self.holes_filled, self.holes_open = _fill_holes(v, f, max_hole_edges)
            if self.holes_filled:
                pairs, same, counts = _manifold_pairs(f)
                n, labels = _components(len(f), pairs)
                f, flip = _fix_winding(f, pairs, same, labels)
        # A pair stays inconsistent when exactly one of its faces was not flipped to match:
        # only on a non-orientable body, where the spanning tree cannot satisfy every edge.
        consistent = not (same ^ flip[pairs[:, 0]] ^ flip[pairs[:, 1]]).any()
        self._flip = flip
        self.normals_fixed = False
        self.vertices, self.faces = v, f
        self.n_bodies = int(n)
        self.labels = labels
        self.valid, self.problem = self._orient_and_check(counts, consistent)

    def _orient_and_check(self, counts: np.ndarray, consistent: bool) -> tuple[bool, str]:
        v, f = self.vertices, self.faces
        if (counts == 1).any():
            return False, f"{int((counts == 1).sum())} open edges"
        if (counts > 2).any():
            return False, f"{int((counts > 2).sum())} non-manifold edges"
        if not consistent:
            return False, "inconsistent winding (non-orientable)"
        n, labels = self.n_bodies, self.labels
        vol = _signed_volumes(v, f, labels, n)
        # Make every body outward first, then turn cavities (odd nesting depth) inward.
        flip_body = vol < 0
        f = f.copy()
        if flip_body.any():
            fl = flip_body[labels]
            f[fl] = f[fl][:, ::-1]
            vol = np.abs(vol)
        depth = _nesting_depth(v, f, labels, n)
        cavity = depth % 2 == 1
        if cavity.any():
            fl = cavity[labels]
            f[fl] = f[fl][:, ::-1]
            vol = np.where(cavity, -vol, vol)
        # Net change per face against the input: a flip by the BFS and a flip of its body can
        # cancel out (a seed face wound the wrong way), and so can a cavity turned twice.
        net = self._flip ^ flip_body[labels] ^ cavity[labels]
        self.normals_fixed = bool(net[: self._n_in].any())
        self.faces = f
        self.depth = depth
        self.volume = float(vol.sum())
        if not self.volume > 0 or (vol[~cavity] <= 0).any():
            return False, "zero or negative volume"
        return True, ""

    def overlapping_bodies(self) -> bool:
        """Whether two top-level bodies' boxes overlap, so they may interpenetrate."""
        if self.n_bodies < 2:
            return False
        top = np.nonzero(self.depth == 0)[0]
        if len(top) < 2:
            return False
        lo, hi = _body_boxes(self.vertices, self.faces, self.labels, self.n_bodies)
        lo, hi = lo[top], hi[top]
        overlap = np.all(lo[:, None, :] < hi[None, :, :], axis=2) & np.all(
            lo[None, :, :] < hi[:, None, :], axis=2
        )
        np.fill_diagonal(overlap, False)
        return bool(overlap.any())


# ---------------------------------------------------------------------------------------
# fragments and separate parts


class PartsFound(Exception):
    """Raised by :func:`repair_mesh` under ``parts = "split"`` when no part was asked for and
    the mesh holds ``count`` separate parts: the caller makes one object per part."""

    def __init__(self, count: int):
        super().__init__(f"{count} separate parts")
        self.count = count


def _hull_planes(points: np.ndarray) -> np.ndarray | None:
    """Facet planes (f, 4) of the convex hull of ``points`` (n, 3): unit normal and offset,
    inside where ``normal . x + offset <= 0``; None for a flat or tiny set qhull cannot hull."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(points).equations
    except (QhullError, ValueError):
        return None


def _hulls_touch(ha: np.ndarray | None, hb: np.ndarray | None, box_gap: float, tol: float) -> bool:
    """Whether two convex hulls (facet planes from :func:`_hull_planes`) come within ``tol``.

    A linear program looks for one point inside both hulls, each grown by ``tol`` along its
    facet normals; a hull qhull could not build falls back to the boxes' gap ``box_gap``.
    """
    from scipy.optimize import linprog

    if ha is None or hb is None:
        return box_gap <= tol
    eq = np.vstack([ha, hb])
    res = linprog(np.zeros(3), A_ub=eq[:, :3], b_ub=-eq[:, 3] + tol, bounds=[(None, None)] * 3,
                  method="highs")
    return bool(res.status == 0)


def _pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Pieces connected through shared vertices: (count, label per face (m,))."""
    n_v = len(vertices)
    m = len(faces)
    rows = np.repeat(np.arange(m), 3)
    graph = scipy.sparse.coo_matrix((np.ones(3 * m), (rows, faces.ravel())), shape=(m, n_v))
    adj = scipy.sparse.bmat([[None, graph], [graph.T, None]])
    _, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
    face_labels = labels[:m]
    _, face_labels = np.unique(face_labels, return_inverse=True)
    return int(face_labels.max()) + 1, face_labels.ravel()


def find_parts(
    vertices: np.ndarray, faces: np.ndarray, touch_tolerance: float
) -> tuple[np.ndarray, np.ndarray, str]:
    """Group a cleaned mesh's pieces into parts that touch, and size each part.

    Pieces (sets of faces joined by shared vertices) whose convex hulls come within
    ``touch_tolerance`` times the largest extent are one part, so touching, interlocking and
    nested pieces (a cavity's shell, a ring through a ring) stay together.

    Args:
        vertices: (n, 3) float64, cleaned (coincident vertices merged).
        faces: (m, 3) int64.
        touch_tolerance: contact distance as a fraction of the largest extent.

    Returns:
        (part of each face (m,) int, numbered 0.. by decreasing size, size of each part (p,),
        ``"volume"`` or ``"area"``: what the sizes measure; volume when every piece is closed).
    """
    n, labels = _pieces(vertices, faces)
    if n == 1:
        return np.zeros(len(faces), dtype=np.int64), np.ones(1), "volume"
    inverse, counts = _edge_groups(faces)
    open_face = (counts[inverse] != 2).reshape(-1, 3).any(axis=1)
    closed = not np.bincount(labels, weights=open_face, minlength=n).any()
    tri = vertices[faces]
    if closed:
        measure = np.abs(_signed_volumes(vertices, faces, labels, n))
    else:
        area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) / 2
        measure = np.bincount(labels, weights=area, minlength=n)
    tol = touch_tolerance * float(np.ptp(vertices, axis=0).max())
    lo, hi = _body_boxes(vertices, faces, labels, n)
    points = [np.unique(faces[labels == i].ravel()) for i in range(n)]
    root = np.arange(n)

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = int(root[i])
        return i

    # Gap between two boxes: the largest per-axis separation (negative when they overlap).
    gap = np.maximum(lo[:, None, :] - hi[None, :, :], lo[None, :, :] - hi[:, None, :]).max(axis=2)
    i_idx, j_idx = np.nonzero(np.triu(gap <= tol, 1))
    # Closest pairs first: they nearly always touch, so most later pairs are already joined
    # and skip the linear program (100 touching boxes: about 100 programs, not 5,000).
    order = np.argsort(gap[i_idx, j_idx], kind="stable")
    planes: dict[int, np.ndarray | None] = {}

    def hull(i: int) -> np.ndarray | None:
        if i not in planes:
            planes[i] = _hull_planes(vertices[points[i]])
        return planes[i]

    for i, j in zip(i_idx[order].tolist(), j_idx[order].tolist()):
        ri, rj = find(i), find(j)
        if ri != rj and _hulls_touch(hull(i), hull(j), float(gap[i, j]), tol):
            root[max(ri, rj)] = min(ri, rj)
    group = np.array([find(i) for i in range(n)])
    _, group = np.unique(group, return_inverse=True)
    size = np.bincount(group, weights=measure)
    # Largest first; ties broken by the part's lowest corner so the numbering is stable.
    corner = np.array([lo[group == g].min(axis=0) for g in range(len(size))])
    order = np.lexsort((corner[:, 2], corner[:, 1], corner[:, 0], -size))
    rank = np.empty(len(size), dtype=np.int64)
    rank[order] = np.arange(len(size))
    return rank[group[labels]], size[order], "volume" if closed else "area"


def _keep_faces(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces ``keep`` (m,) bool and only the vertices they use."""
    f = faces[keep]
    used = np.unique(f)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[f]


def _select_parts(
    v: np.ndarray, f: np.ndarray, cfg: RepairConfig, part: int | None, flags: list[str], info: dict
) -> tuple[np.ndarray, np.ndarray]:
    """Drop stray fragments, then apply ``cfg.parts`` (see :func:`repair_mesh`)."""
    if cfg.parts not in _PARTS:
        raise StageError("repair", f"unknown parts setting {cfg.parts!r}; known: {', '.join(_PARTS)}")
    if part is not None and cfg.parts != "split":
        raise StageError("repair", f"part {part} asked for, but parts = {cfg.parts!r}")
    if part is None and cfg.fragment_share <= 0 and cfg.parts == "keep":
        return v, f
    rank, size, measure = find_parts(v, f, cfg.touch_tolerance)
    big = size >= cfg.fragment_share * size.sum()
    n_frag = int((~big).sum())
    n_parts = int(big.sum())
    if n_frag:
        flags.append("fragments_dropped")
        info["fragments_dropped"] = n_frag
        info["fragments_share"] = float(size[~big].sum() / size.sum())
        info["fragments_measure"] = measure
    if n_parts > 1:
        info["parts"] = n_parts
        if cfg.parts == "reject":
            raise StageError("repair", f"{n_parts} separate parts (parts = \"reject\")")
        if cfg.parts == "split" and part is None:
            raise PartsFound(n_parts)
        if cfg.parts == "largest":
            flags.append("parts_dropped")
            big = np.arange(len(size)) == 0
    if part is not None:
        if not 1 <= part <= n_parts:
            raise StageError("repair", f"part {part} asked for, but the mesh has {n_parts}")
        info["part"] = part
        big = np.arange(len(size)) == part - 1
    if big.all():
        return v, f
    return _keep_faces(v, f, big[rank])


# ---------------------------------------------------------------------------------------
# manifold3d and voxel fallbacks


def _to_manifold(vertices: np.ndarray, faces: np.ndarray, merge: bool = False):
    import manifold3d

    mesh = manifold3d.Mesh64(
        vert_properties=np.ascontiguousarray(vertices, dtype=np.float64),
        tri_verts=np.ascontiguousarray(faces, dtype=np.uint32),
    )
    if merge:
        mesh.merge()
    try:
        solid = manifold3d.Manifold(mesh)
    except _manifold_errors() as e:
        # manifold3d 4 raises on input that is not a 2-manifold, where 2.x and 3.x gave a
        # Manifold whose status() said so; both mean "not this way".
        log.debug("manifold3d refused the mesh: %s", e)
        return None
    if solid.status() != manifold3d.Error.NoError or solid.is_empty():
        return None
    return solid


def _manifold_errors() -> tuple[type[BaseException], ...]:
    """The exceptions manifold3d raises for invalid input (``ManifoldError`` from 4.0 on)."""
    import manifold3d

    err = getattr(manifold3d, "ManifoldError", None)
    return (err,) if isinstance(err, type) and issubclass(err, BaseException) else ()


def _from_manifold(solid) -> tuple[np.ndarray, np.ndarray]:
    out = solid.to_mesh64()
    return np.asarray(out.vert_properties, dtype=np.float64)[:, :3], np.asarray(
        out.tri_verts, dtype=np.int64
    )


def _union_bodies(att: _Attempt) -> tuple[np.ndarray, np.ndarray] | None:
    """Union of the top-level bodies (each with its cavities), so overlaps count once."""
    import manifold3d

    parts = []
    top = np.nonzero(att.depth == 0)[0]
    # A cavity belongs to the innermost top-level body whose box holds it; cavities are rare
    # enough that giving each to the first body that contains its box is adequate.
    lo, hi = _body_boxes(att.vertices, att.faces, att.labels, att.n_bodies)
    owner = np.full(att.n_bodies, -1)
    owner[top] = top
    for i in np.nonzero(att.depth > 0)[0]:
        holders = [j for j in top if np.all(lo[i] >= lo[j]) and np.all(hi[i] <= hi[j])]
        owner[i] = holders[0] if holders else i
    for j in np.unique(owner):
        f = att.faces[np.isin(att.labels, np.nonzero(owner == j)[0])]
        solid = _to_manifold(att.vertices, f)
        if solid is None:
            return None
        parts.append(solid)
    try:
        result = manifold3d.Manifold.batch_boolean(parts, manifold3d.OpType.Add)
    except _manifold_errors() as e:
        log.debug("manifold3d union failed: %s", e)
        return None
    if result.status() != manifold3d.Error.NoError or result.is_empty() or not result.volume() > 0:
        return None
    return _from_manifold(result)


def _manifold_fallback(
    vertices: np.ndarray, faces: np.ndarray, cfg: RepairConfig
) -> tuple[_Attempt | None, str]:
    """Weld cracks with a growing tolerance and retry; then manifold3d's own merge."""
    scale = float(np.ptp(vertices, axis=0).max())
    last = "no candidate"
    for rel in (1e-6, 1e-5, 1e-4, 1e-3):
        v, f = _weld(vertices, faces, rel * scale)
        att = _Attempt(v, f, cfg.max_hole_edges)
        if att.valid:
            return att, f"welded at {rel:g} of the size"
        last = att.problem
    v, f, _, _ = _clean(vertices, faces)
    solid = _to_manifold(v, f, merge=True)
    if solid is not None and solid.volume() > 0:
        att = _Attempt(*_from_manifold(solid), cfg.max_hole_edges, clean=False)
        if att.valid:
            return att, "manifold3d merge"
        last = att.problem
    return None, last


def _mark_surface(grid: np.ndarray, tri: np.ndarray, lo: np.ndarray, pitch: float) -> None:
    """Set every voxel of ``grid`` that a triangle of ``tri`` (m, 3, 3) passes through.

    Each triangle is sampled on a barycentric lattice with spacing at most half a voxel, so
    no crossed voxel is missed; deterministic, unlike random surface sampling. Points are made
    and dropped in chunks of about a million, since a long sliver needs many.
    """
    spacing = pitch / 2
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    steps = np.maximum(1, np.ceil(edge / spacing)).astype(np.int64)

    def mark(points: np.ndarray) -> None:
        idx = np.floor((points - lo) / pitch).astype(np.int64) + 2  # 2 cells of empty padding
        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True

    mark(tri.reshape(-1, 3))
    for n in np.unique(steps):
        if n == 1:
            continue
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = (i + j) <= n
        w = np.column_stack([i[keep], j[keep], n - i[keep] - j[keep]]) / n  # (p, 3) barycentric
        group = tri[steps == n]
        chunk = max(1, 1_000_000 // len(w))
        for start in range(0, len(group), chunk):
            mark(np.einsum("pw,kwd->kpd", w, group[start : start + chunk]).reshape(-1, 3))


def _voxel_fallback(
    vertices: np.ndarray, faces: np.ndarray, cfg: RepairConfig
) -> tuple[_Attempt | None, str]:
    """Voxelise the surface, fill the inside, marching cubes, simplify with manifold3d."""
    from scipy import ndimage
    from skimage.measure import marching_cubes

    lo = vertices.min(axis=0)
    size = float(np.ptp(vertices, axis=0).max())
    pitch = size * cfg.voxel_pitch_fraction
    if not pitch > 0:
        return None, "zero size"
    shape = np.floor(np.ptp(vertices, axis=0) / pitch).astype(np.int64) + 5
    grid = np.zeros(shape, dtype=bool)
    _mark_surface(grid, vertices[faces], lo, pitch)
    # Closing with a 3x3x3 cube seals diagonal gaps so the fill sees a closed shell.
    grid = ndimage.binary_closing(grid, structure=np.ones((3, 3, 3), bool), border_value=0)
    grid = ndimage.binary_fill_holes(grid)
    if grid.sum() == 0:
        return None, "voxelisation is empty"
    vol = ndimage.gaussian_filter(grid.astype(np.float32), sigma=0.5)
    verts, tris, _, _ = marching_cubes(vol, level=0.5)
    verts = (verts - 2 + 0.5) * pitch + lo
    tris = tris.astype(np.int64)
    solid = _to_manifold(verts, tris)
    if solid is not None and solid.volume() < 0:
        # skimage winds faces by the gradient sign; for a filled grid they point inward.
        solid = _to_manifold(verts, tris[:, ::-1])
    if solid is None or not solid.volume() > 0:
        return None, "marching cubes surface is not a closed 2-manifold"
    solid = solid.simplify(pitch * 0.25)
    att = _Attempt(*_from_manifold(solid), cfg.max_hole_edges, clean=False)
    return (att, f"voxel pitch {pitch:.3g} m") if att.valid else (None, att.problem)


def _decimate(
    vertices: np.ndarray, faces: np.ndarray, target: int
) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces)
    )
    m = m.simplify_quadric_decimation(target_number_of_triangles=int(target))
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)


# ---------------------------------------------------------------------------------------


def repair_mesh(
    mesh: trimesh.Trimesh, cfg: RepairConfig, part: int | None = None
) -> tuple[trimesh.Trimesh, list[str], dict]:
    """Make ``mesh`` a valid closed solid with outward normals.

    Steps: merge duplicate vertices (also across UV/normal seams), drop degenerate and
    duplicate faces, drop stray fragments (pieces that touch nothing and are under
    ``cfg.fragment_share`` of the whole) and apply ``cfg.parts`` to separate large parts,
    decimate above ``cfg.max_faces``, make winding consistent, fill holes of
    at most ``cfg.max_hole_edges`` edges, orient every body outward (cavities inward), union
    interpenetrating bodies. A mesh that is still not a valid solid goes through
    ``cfg.fallback`` and then the other fallback.

    Args:
        mesh: vertices (n, 3) float64 in metres, faces (m, 3); left unchanged.
        cfg: repair settings.
        part: under ``parts = "split"``, which part (1 = the largest) to make the object of.

    Returns:
        (solid, flags, info): flags from ``fragments_dropped``, ``parts_dropped``,
        ``decimated``, ``normals_fixed`` (faces wound inward or against their neighbours were
        turned), ``holes_filled``, ``remeshed``, ``multi_body``; info has ``faces_in``, ``faces_out``, ``vertices_out``,
        ``watertight_in`` (closed after merging seams, before any other fix),
        ``components_in``, ``components``, ``degenerate_faces``, ``duplicate_faces``,
        ``holes_filled``, ``unioned``, ``method`` (``clean``, ``manifold`` or ``voxel``),
        ``fallback_note`` and ``volume_m3``; and only where they apply, ``fragments_dropped``
        (count), ``fragments_share``, ``fragments_measure`` (``volume`` or ``area``),
        ``parts`` (separate parts found) and ``part`` (the one kept).

    Raises:
        StageError: ("repair", reason) when no valid solid can be made, or under
            ``parts = "reject"`` when the mesh has several parts.
        PartsFound: under ``parts = "split"`` with ``part`` None and several parts.
    """
    if cfg.fallback not in _FALLBACKS:
        raise StageError(
            "repair", f"unknown fallback {cfg.fallback!r}; known: {', '.join(_FALLBACKS)}"
        )
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) == 0:
        raise StageError("repair", "mesh has no faces")
    flags: list[str] = []
    info: dict = {"faces_in": int(len(faces))}

    v, f, n_degenerate, n_duplicate = _clean(vertices, faces)
    if len(f) == 0:
        raise StageError("repair", "every face is degenerate (zero area)")
    # A sheet with all vertices in one plane has no inside; the voxel fallback would invent a
    # one-voxel-thick plate, so it is rejected instead.
    spread = np.linalg.svd(v - v.mean(axis=0), compute_uv=False)
    if spread[-1] <= 1e-9 * spread[0]:
        raise StageError("repair", "flat: all vertices lie in one plane, so there is no volume")
    # Before decimation and scaling: the scale must be fitted to the object, not to the
    # spread of stray fragments around it.
    v, f = _select_parts(v, f, cfg, part, flags, info)
    if len(f) > cfg.max_faces:
        _, _, counts = _manifold_pairs(f)
        info["watertight_in"] = bool((counts == 2).all())
        v, f = _decimate(v, f, cfg.max_faces)
        flags.append("decimated")

    # Already cleaned above, unless decimation made new slivers.
    att = _Attempt(v, f, cfg.max_hole_edges, clean="decimated" in flags)
    normals_fixed = att.valid and att.normals_fixed
    closed_in = getattr(att, "watertight_in", False)
    info.setdefault("watertight_in", closed_in)
    info["components_in"] = getattr(att, "components_in", 0)
    info["degenerate_faces"] = int(n_degenerate)
    info["duplicate_faces"] = int(n_duplicate)
    method, note = "clean", ""
    problem = att.problem
    if att.valid and att.holes_filled:
        flags.append("holes_filled")
    info["holes_filled"] = int(att.holes_filled) if att.valid else 0

    unioned = False
    if att.valid and att.overlapping_bodies() and cfg.fallback != "none":
        # Interpenetrating bodies would count the shared volume twice in the mass integral.
        joined = _union_bodies(att)
        if joined is not None:
            candidate = _Attempt(*joined, cfg.max_hole_edges, clean=False)
            if candidate.valid:
                att, unioned = candidate, True

    if not att.valid:
        order = (
            []
            if cfg.fallback == "none"
            else [cfg.fallback] + [x for x in ("manifold", "voxel") if x != cfg.fallback]
        )
        notes = []
        for name in order:
            runner = _manifold_fallback if name == "manifold" else _voxel_fallback
            candidate, why = runner(v, f, cfg)
            if candidate is not None:
                att, method, note = candidate, name, why
                break
            notes.append(f"{name}: {why}")
        if not att.valid:
            tried = f"; fallbacks failed ({'; '.join(notes)})" if notes else " (fallback disabled)"
            raise StageError("repair", f"not a valid solid: {problem}{tried}")
        flags.append("remeshed")
    elif normals_fixed:
        flags.append("normals_fixed")

    if att.n_bodies > 1:
        flags.append("multi_body")
    info.update(
        {
            "faces_out": int(len(att.faces)),
            "vertices_out": int(len(att.vertices)),
            "components": int(att.n_bodies),
            "unioned": unioned,
            "method": method,
            "fallback_note": note,
            "volume_m3": float(att.volume),
        }
    )
    out = trimesh.Trimesh(vertices=att.vertices, faces=att.faces, process=False, validate=False)
    return out, flags, info
