"""Collision stage: convex decomposition with CoACD, run in a killable child process.

A convex mesh skips CoACD and gets its own hull. Anything else goes up a retry ladder, one
CoACD run per rung, each in a fresh ``python -m curate.mesh._coacd_worker`` process with
``OMP_NUM_THREADS=1`` and a CPU-time limit, because CoACD can ``abort()`` or segfault on some
inputs (CoACD issues #23 #63 #71). A crash or a timeout costs one rung, never the build.

CoACD only cuts along axis-aligned planes, so the frame it sees matters: after the pose
stage's random rotation, the plain rung needed 5-25x the hulls or timed out on most
pybullet_data objects. The mesh is therefore handed to CoACD in its source axes when the caller
passes ``source_rotation``, and the hulls are turned back. The rungs (see
``docs/collision.md`` for the measurements behind them):

1. ``off``: no CoACD remesh. The input is already a watertight solid, and the remesh is what
   makes CoACD slow and inflates its hulls (CoACD issue #67).
2. ``off-f32``: the same run with the vertices rounded to float32. CoACD is chaotic in its
   exact input (one solid segfaulted at one rounding and took 0.7 s at three others), so a
   crash or hang of ``off`` gets a second, cheap draw.
3. ``off-pca``: the same with CoACD's principal-axis alignment. It goes first when no source
   frame is known.
4. ``off-fine``: the remesh-off run at half the threshold, after a usable result over the
   error limit.
5. ``remesh``: CoACD's manifold remesh at ``preprocess_resolution``, for inputs its own
   manifold check does not accept or that crash it with the remesh off.
6. ``coarse``: remesh, a coarser concavity threshold and a shorter tree search.

The plain run gets at most ``plain_timeout_s`` CPU seconds, every other attempt ``timeout_s``,
and all of them together ``budget_s``:
CPU time rather than wall-clock time, so a machine busy with other work does not cut an attempt
short and change which rung wins. Every hull is
clipped to the mesh's bounding box: a hull of the mesh's own points cannot leave it, so what
does is remesh inflation, which would change the object's size and lift it off the ground.
Every attempt is measured (hull count, hull volume over mesh volume, distance error both ways),
and the first one within the error limit (``max_error_mm``) is kept. CoACD gets a faithful
decimation of a large mesh (``input_faces``); the error is measured against the full one. A
result with more than ``max_hulls`` hulls is merged here, the pairs that add the least error
first (flag ``hulls_merged``); if that is over the limit, the merge's hulls at up to
``max_hulls_over_limit`` are tried (flag ``hulls_over_cap``), then a finer CoACD run
(``off-fine``). When nothing is within the limit, the most accurate usable result wins, and
when nothing beats it, the mesh's convex hull is used (flag ``hull_fallback``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import trimesh

from curate.config import DecomposeConfig
from curate.errors import StageError
from curate.mesh._coacd_worker import LIMITS_ENV, PARENT_ENV

WORKER_MODULE = "curate.mesh._coacd_worker"

# Hulls thinner than this (m^3, i.e. a 0.1 mm cube) are slivers CoACD leaves at cuts; they add
# contact noise and nothing else.
_MIN_HULL_VOLUME = 1e-12

# CoACD gets its input on a grid of 10^-9 m (see _Job).
_SNAP_DECIMALS = 9

# A hull-surface point within this distance (m) of another hull, or inside it, lies on an internal
# cut face: CoACD's neighbouring parts share their cut planes exactly, up to rounding.
_INSIDE_EPS = 1e-6


@dataclass
class _Candidate:
    """One usable decomposition and its measured quality."""

    label: str
    hulls: list[trimesh.Trimesh]
    quality: dict[str, float]
    flags: list[str] = field(default_factory=list)
    raw: list[trimesh.Trimesh] | None = None
    """CoACD's hulls before they were merged to ``max_hulls`` (None when not merged)."""
    steps: dict[int, list[trimesh.Trimesh]] | None = None
    """The merge's hulls at the counts past ``max_hulls`` it went through (hull count -> hulls)."""


def decompose(
    mesh: trimesh.Trimesh,
    cfg: DecomposeConfig,
    seed: int,
    *,
    source_rotation: np.ndarray | None = None,
    max_p95_error_mm: float | None = None,
    budget_s: float | None = None,
    memory_bytes: int | None = None,
) -> tuple[list[trimesh.Trimesh], dict]:
    """Convex decomposition of a watertight solid for collision.

    Args:
        mesh: the object in its resting pose, metres, a watertight solid.
        cfg: CoACD settings, hull cap, per-attempt timeout and error sampling.
        seed: seeds CoACD and the error sampling; the same seed gives the same hulls.
        source_rotation: ``(3, 3)`` rotation that turned the source mesh into ``mesh`` (the
            pose stage's ``rotation``). CoACD only cuts along axis-aligned planes, so it is run
            in the source frame, where modelled objects have their flat faces on the axes;
            after a random rotation it needed 5-25x the hulls or timed out (docs/collision.md).
            Without it the ladder starts with CoACD's own PCA alignment instead.
        max_p95_error_mm: largest error (``max(p95_error_mm, miss_max_mm)``) an attempt may
            have to be accepted. Default: ``cfg.threshold`` times the largest extent, in mm
            (2.75 mm for 0.05 on a 5.5 cm object); CoACD's concavity is measured on the mesh
            scaled to [-1, 1], so this is twice its own bound.
        budget_s: CPU-time limit of all CoACD runs together, in CPU seconds of the children
            (default ``2 * cfg.timeout_s``); each attempt gets at most ``cfg.timeout_s`` of
            what is left. CPU time, so a loaded machine does not change which rung wins.
        memory_bytes: address-space limit of each CoACD child (``[limits]``), or None.

    Returns:
        ``(hulls, stats)``: the convex hulls (each a closed convex ``trimesh.Trimesh``, in
        the mesh's frame, inside the mesh's bounding box) and a stats dict with ``method``
        (``"convex"`` or ``"coacd"``), ``hull_count``, ``hull_volume_ratio`` (sum of hull
        volumes / mesh volume), ``p95_error_mm`` and ``max_error_mm`` (how far the hulls stick
        out of the mesh), ``miss_p95_mm`` and ``miss_max_mm`` (how far the mesh sticks out of
        the hulls),
        ``attempts`` (``[{label, params, outcome, seconds, ...}]``), ``chosen`` (the label
        kept), ``seconds`` and ``flags``.

    Raises:
        StageError: ``("collision", reason)`` when the input is not a solid or no convex
            shape at all can be built from it.
    """
    start = time.perf_counter()
    _check_solid(mesh)
    extent_mm = float(np.max(mesh.extents)) * 1000.0
    if max_p95_error_mm is not None:
        limit_mm = float(max_p95_error_mm)
    elif cfg.max_error_mm > 0:
        limit_mm = float(cfg.max_error_mm)
    else:
        limit_mm = max(cfg.threshold * extent_mm, 0.05)
    try:
        hull = _clean_hull(mesh.vertices)
    except ValueError as e:
        raise StageError("collision", f"no convex hull can be built ({e})") from e
    convex = mesh.volume >= (1.0 - cfg.convex_tolerance) * hull.volume
    hull, thinned = thin_hull(hull, cfg.max_hull_vertices)
    thin_flags = ["hulls_thinned"] if thinned else []

    if convex:
        quality = measure_error(mesh, [hull], cfg.error_samples, seed)
        stats = _stats("convex", [hull], quality, [], thin_flags, start)
        stats["chosen"] = "convex"
        return [hull], stats

    job = _Job(mesh, source_rotation, cfg, seed, limit_mm, budget_s, memory_bytes)
    candidates: list[_Candidate] = []
    chosen: _Candidate | None = None
    # What the plain runs gave: "failed" (crashed, timed out, nothing usable) or "over" (usable,
    # over the error limit). Retries redraw after a failure and a refinement follows a result
    # that was only too coarse; the remesh fallbacks run only while nothing usable exists.
    plain = "failed"
    for rung in ladder(cfg, seed, source_frame=source_rotation is not None):
        if (rung.role == "retry" and plain != "failed") or (rung.role == "refine" and plain != "over"):
            continue
        if rung.role == "fallback" and candidates:
            continue
        cand = job.attempt(rung)
        if cand is None:
            continue
        if rung.role in ("plain", "retry"):
            plain = "over"
        if len(cand.hulls) > cfg.max_hulls:
            cand = job.cap(cand)
        candidates.append(cand)
        if _within(cand.quality, limit_mm):
            chosen = cand
            break
        if cand.steps:
            chosen = job.over_cap(cand)
            if chosen is not None:
                break

    if chosen is None:
        hull_quality = measure_error(mesh, [hull], cfg.error_samples, seed)
        candidates.append(_Candidate("hull", [hull], hull_quality, ["hull_fallback", *thin_flags]))
        # Most accurate first; fewer hulls break ties so the plain hull wins an equal race.
        chosen = min(candidates, key=lambda c: (_score(c.quality), len(c.hulls)))
        if chosen.label != "hull":
            chosen.flags.append("coacd_high_error")

    method = "convex" if chosen.label == "hull" else "coacd"
    stats = _stats(method, chosen.hulls, chosen.quality, job.attempts, chosen.flags, start)
    stats["chosen"] = chosen.label
    return chosen.hulls, stats


class Rung(NamedTuple):
    """One step of the retry ladder."""

    label: str
    """Name in ``attempts`` (and for the test fault hook)."""
    params: dict[str, Any]
    """Keyword arguments of ``coacd.run_coacd``."""
    rounding: str
    """How the vertices handed to CoACD are rounded: ``"grid"`` (to 1 nm after turning to the
    source frame, none otherwise) or ``"float32"``. CoACD is chaotic in its exact input: the
    same solid that segfaults at one rounding decomposes in 0.7 s at another, so the second
    rung is the same run on a slightly different input."""
    role: str = "plain"
    """``"plain"``: the first run; ``"retry"``: another draw, run only when the plain runs so
    far failed (crash, timeout, nothing usable); ``"refine"``: a finer run, only when the plain
    result was usable but over the error limit; ``"fallback"``: only while no run so far gave
    anything usable."""


def ladder(cfg: DecomposeConfig, seed: int, source_frame: bool = True) -> list[Rung]:
    """The retry ladder, in order.

    With ``source_frame`` the mesh is handed to CoACD in its source axes and the plain
    ``off`` rungs come first; without it, ``off-pca`` (CoACD aligns the principal axes) does.
    """
    base: dict[str, Any] = {
        "threshold": float(cfg.threshold),
        "max_convex_hull": -1,
        "resolution": int(cfg.resolution),
        "mcts_iterations": int(cfg.mcts_iterations),
        "mcts_nodes": int(cfg.mcts_nodes),
        "mcts_max_depth": int(cfg.mcts_max_depth),
        "preprocess_resolution": int(cfg.preprocess_resolution),
        "pca": False,
        # CoACD takes a 32-bit seed; fold the 63-bit derived seed into it.
        "seed": int(seed) % (2**31 - 1),
    }
    off = {**base, "preprocess_mode": "off"}
    remesh = {**base, "preprocess_mode": "on", "pca": not source_frame}
    coarse = {
        **remesh,
        "threshold": min(max(2.0 * cfg.threshold, 0.1), 1.0),
        "resolution": max(int(cfg.resolution) // 2, 250),
        "mcts_iterations": max(int(cfg.mcts_iterations) // 2, 10),
        "mcts_max_depth": max(int(cfg.mcts_max_depth) - 1, 1),
        "preprocess_resolution": max(min(int(cfg.preprocess_resolution), 20), 10),
    }
    # Half the concavity bound: CoACD cuts more where the shape is concave, so the extra hulls
    # go where the error was; merging brings them back under max_hulls where that costs least.
    fine = {**off, "threshold": max(0.5 * float(cfg.threshold), 0.01)}
    if source_frame:
        first = [Rung("off", off, "grid"), Rung("off-f32", off, "float32", "retry"),
                 Rung("off-pca", {**off, "pca": True}, "grid", "retry")]
    else:
        first = [Rung("off-pca", {**off, "pca": True}, "grid"), Rung("off", off, "grid", "retry"),
                 Rung("off-f32", off, "float32", "retry")]
        fine = {**fine, "pca": True}
    return [*first, Rung("off-fine", fine, "grid", "refine"), Rung("remesh", remesh, "grid", "fallback"),
            Rung("coarse", coarse, "grid", "fallback")]


def run_coacd(
    mesh: trimesh.Trimesh,
    params: dict[str, Any],
    timeout_s: float,
    label: str = "run",
    *,
    memory_bytes: int | None = None,
    wall_timeout_s: float | None = None,
) -> tuple[list[tuple[np.ndarray, np.ndarray]] | None, str]:
    """One CoACD run in a child process.

    Args:
        mesh: the input solid.
        params: keyword arguments of ``coacd.run_coacd``.
        timeout_s: CPU-time limit of the child, in CPU seconds; it is killed past it.
        label: rung name, passed to the child (the test fault hook keys on it).
        memory_bytes: address-space limit (``RLIMIT_AS``) of the child, or None.
        wall_timeout_s: wall-clock backstop for a child that stops using CPU (default
            ``WALL_FACTOR`` times ``timeout_s``).

    Returns:
        ``(parts, outcome)``: ``parts`` is a list of ``(vertices (k, 3) float64,
        faces (j, 3) int64)`` or None when the run failed, and ``outcome`` is ``"ok"`` or
        why it failed (``"crashed (SIGABRT)"``, ``"timeout after 180 s CPU"``, ...).
    """
    parts, outcome, _ = run_coacd_measured(mesh, params, timeout_s, label, memory_bytes=memory_bytes,
                                           wall_timeout_s=wall_timeout_s)
    return parts, outcome


WALL_FACTOR = 10.0
"""A child is killed after this many times its CPU limit in wall-clock time even if it never
used the CPU (a deadlock); on a machine this much oversubscribed the limit is wall-clock again."""

_POLL_S = 0.05


def run_coacd_measured(
    mesh: trimesh.Trimesh,
    params: dict[str, Any],
    timeout_s: float,
    label: str = "run",
    *,
    memory_bytes: int | None = None,
    wall_timeout_s: float | None = None,
) -> tuple[list[tuple[np.ndarray, np.ndarray]] | None, str, float]:
    """:func:`run_coacd`, also returning the CPU seconds the child used.

    The CPU limit is what makes a build's bytes independent of how loaded the machine is:
    CoACD needs about the same CPU time for the same input however many other processes
    share the cores, while its wall-clock time grows with them. The parent reads the child's
    CPU time from ``/proc`` every 50 ms; ``RLIMIT_CPU`` (a whole second above the limit) is
    the backstop where ``/proc`` is missing.
    """
    wall = float(wall_timeout_s) if wall_timeout_s is not None else WALL_FACTOR * float(timeout_s) + 5.0
    with tempfile.TemporaryDirectory(prefix="curate-coacd-") as tmp:
        src = Path(tmp) / "in.npz"
        dst = Path(tmp) / "out.npz"
        log = Path(tmp) / "stderr.txt"
        with open(src, "wb") as fh:
            np.savez(
                fh,
                vertices=np.asarray(mesh.vertices, dtype=np.float64),
                faces=np.asarray(mesh.faces, dtype=np.int64),
                params=np.array(json.dumps(params, sort_keys=True)),
                label=np.array(label),
            )
        env = _child_env()
        env[LIMITS_ENV] = _limits_env(timeout_s, memory_bytes)
        with open(log, "wb") as err:
            proc = subprocess.Popen(
                [sys.executable, "-m", WORKER_MODULE, str(src), str(dst)],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=env,
                # Own process group, so a kill also reaches anything the child started.
                start_new_session=True,
            )
            try:
                rc, cpu, why = _wait_cpu(proc, float(timeout_s), wall)
            except BaseException:
                _kill(proc)
                raise
        if why:
            return None, why, cpu
        if rc != 0:
            if rc < 0:
                try:
                    name = signal.Signals(-rc).name
                except ValueError:
                    name = f"signal {-rc}"
                if -rc == signal.SIGXCPU:
                    return None, f"timeout after {round(timeout_s, 1):g} s CPU", cpu
                why = f"crashed ({name})"
            else:
                why = f"exit code {rc}"
            tail = _tail(log)
            if "MemoryError" in tail or "bad_alloc" in tail:
                why = f"out of memory (address space capped at {(memory_bytes or 0) >> 20} MiB), {why}"
            return None, f"{why}: {tail}" if tail else why, cpu
        if not dst.exists():
            return None, "no output written", cpu
        with np.load(dst, allow_pickle=False) as data:
            count = int(data["count"])
            parts = [(np.array(data[f"v{i}"]), np.array(data[f"f{i}"])) for i in range(count)]
        return parts, "ok", cpu


def _limits_env(cpu_s: float, memory_bytes: int | None) -> str:
    """The ``LIMITS_ENV`` value: ``RLIMIT_CPU`` a second above the limit (the backstop where
    the parent cannot read /proc) and the ``RLIMIT_AS`` bytes (0 = none)."""
    import math

    return f"{int(math.ceil(cpu_s)) + 1},{int(memory_bytes or 0)}"


def _child_cpu(pid: int) -> float | None:
    """CPU seconds (user + system) a live child has used, from /proc (None where missing)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _wait_cpu(proc: subprocess.Popen, cpu_s: float, wall_s: float) -> tuple[int | None, float, str]:
    """Wait for ``proc``; kill it past ``cpu_s`` CPU seconds or ``wall_s`` wall seconds.

    Returns (return code, CPU seconds used, "" or why it was killed).
    """
    t0 = time.monotonic()
    cpu = 0.0
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return proc.returncode, usage.ru_utime + usage.ru_stime, ""
        used = _child_cpu(proc.pid)
        if used is not None:
            cpu = used
        if cpu > cpu_s:
            _kill(proc)
            return None, cpu, f"timeout after {round(cpu_s, 1):g} s CPU"
        if time.monotonic() - t0 > wall_s:
            _kill(proc)
            return None, cpu, f"timeout after {round(wall_s, 1):g} s wall clock (the child used {cpu:.1f} s CPU)"
        time.sleep(_POLL_S)


def measure_error(
    mesh: trimesh.Trimesh, hulls: list[trimesh.Trimesh], n_samples: int, seed: int
) -> dict[str, float]:
    """Distance between a solid and its hulls, in mm, from seeded surface samples.

    ``p95_error_mm`` / ``max_error_mm``: how far the collision surface sticks out of the
    mesh. Points are sampled on the hulls (``n_samples``, area-weighted); those inside or on
    another hull are dropped (they are not collision surface), and so are those inside the
    mesh, which are CoACD's internal cut faces or undershoot. What is left is measured to the
    mesh surface. ``miss_p95_mm`` / ``miss_max_mm``: the undershoot, from points on the mesh
    surface to the hull union, 0 where a hull covers them; it catches parts CoACD dropped or
    shaved.
    ``hull_volume_ratio``: the sum of hull volumes over the mesh volume.
    """
    n = max(int(n_samples), 16)
    combined = trimesh.util.concatenate(hulls)
    owner = np.repeat(np.arange(len(hulls)), [len(h.faces) for h in hulls])
    pts, face_idx = trimesh.sample.sample_surface(combined, n, seed=_sub_seed(seed, 1))
    planes = [_planes(h) for h in hulls]
    keep = np.ones(len(pts), dtype=bool)
    if len(hulls) > 1:
        src = owner[face_idx]
        for j, (normals, offsets) in enumerate(planes):
            depth = (pts @ normals.T + offsets).max(axis=1)
            keep &= ~((depth <= _INSIDE_EPS) & (src != j))

    signed = _surface_distance(mesh)(pts[keep])
    excess = signed[signed > 0]
    if len(excess) == 0:
        excess = np.zeros(1)

    mesh_pts, _ = trimesh.sample.sample_surface(mesh, n, seed=_sub_seed(seed, 2))
    outside = np.full(len(mesh_pts), np.inf)
    for normals, offsets in planes:
        # Largest plane violation: a lower bound on the distance to a convex hull, 0 inside.
        outside = np.minimum(outside, (mesh_pts @ normals.T + offsets).max(axis=1))
    outside = np.clip(outside, 0.0, None)

    volume = float(sum(h.volume for h in hulls))
    return {
        "p95_error_mm": float(np.percentile(excess, 95)) * 1000.0,
        "max_error_mm": float(excess.max()) * 1000.0,
        "miss_p95_mm": float(np.percentile(outside, 95)) * 1000.0,
        "miss_max_mm": float(outside.max()) * 1000.0,
        "hull_volume_ratio": volume / float(mesh.volume),
    }


_MERGE_REACH = 0.02
"""Hulls whose boxes are farther apart than this share of the object's size are not paired."""


def merge_hulls(
    hulls: list[trimesh.Trimesh],
    max_hulls: int,
    max_vertices: int = 0,
    mesh: trimesh.Trimesh | None = None,
) -> list[trimesh.Trimesh]:
    """Greedily merge pairs of hulls until at most ``max_hulls`` remain.

    Each step merges the pair whose joint hull costs least: with ``mesh``, the farthest its new
    surface (the part of the joint hull outside both parts) sticks out of the mesh, which is
    the error ``measure_error`` charges; without it, the volume it adds. Merging by the error
    keeps the hulls where the shape needs them (a bowl's 55 CoACD hulls merged to 32: 1.41 mm
    against 1.77 mm by volume; docs/collision.md). Only neighbours are paired (boxes less than
    ``_MERGE_REACH`` of the object's size apart; every pair when no neighbours are left):
    CoACD's parts share their cut planes, so neighbours touch, and with a reach of a tenth of
    the size a bowl's merge took 3x as long (1.24 s against 0.42 s). Merged hulls are thinned
    to ``max_vertices`` (0 = no limit). Deterministic: ties go to the lowest pair.

    Args:
        hulls: convex hulls (closed ``trimesh.Trimesh``), metres.
        max_hulls: how many may remain.
        max_vertices: vertex cap of a merged hull (``thin_hull``), 0 = none.
        mesh: the solid the hulls approximate, for the error-driven cost.
    """
    return merge_hulls_at(hulls, [max_hulls], max_vertices, mesh)[max(int(max_hulls), 1)]


def merge_hulls_at(
    hulls: list[trimesh.Trimesh],
    counts: list[int],
    max_vertices: int = 0,
    mesh: trimesh.Trimesh | None = None,
) -> dict[int, list[trimesh.Trimesh]]:
    """One greedy merge (:func:`merge_hulls`) down to the smallest of ``counts``, with the
    hulls it had on the way at each count: ``{count: hulls}``. A count at or above the input's
    hull count gives the input."""
    from scipy.spatial import ConvexHull

    wanted = sorted({max(int(c), 1) for c in counts}, reverse=True)
    out: dict[int, list[trimesh.Trimesh]] = {c: hulls for c in wanted if c >= len(hulls)}
    wanted = [c for c in wanted if c < len(hulls)]
    if not wanted:
        return out
    points = [np.asarray(h.vertices, dtype=np.float64) for h in hulls]
    volumes = [float(h.volume) for h in hulls]
    planes = [_planes(h) for h in hulls]
    lo = [p.min(axis=0) for p in points]
    hi = [p.max(axis=0) for p in points]
    reach = _MERGE_REACH * float(np.ptp(np.vstack(points), axis=0).max())
    distance = _surface_distance(mesh) if mesh is not None else None

    def near(i: int, j: int) -> bool:
        gap = np.maximum(lo[i] - hi[j], lo[j] - hi[i])
        return bool(np.all(gap <= reach))

    def costs(pairs: list[tuple[int, int]]) -> dict[tuple[int, int], float]:
        if distance is None:
            return {(i, j): float(ConvexHull(np.vstack([points[i], points[j]])).volume) - volumes[i] - volumes[j]
                    for i, j in pairs}
        # One distance query for every pair's new surface: the per-call overhead dominates
        # when each pair asks for a few hundred points.
        new, owner = [], []
        for n, (i, j) in enumerate(pairs):
            pts = _new_surface(np.vstack([points[i], points[j]]), planes[i], planes[j])
            new.append(pts)
            owner.append(np.full(len(pts), n))
        cost = np.zeros(len(pairs))
        if new and sum(len(x) for x in new):
            d = distance(np.vstack(new))
            np.maximum.at(cost, np.concatenate(owner), np.clip(d, 0.0, None))
        return {pair: float(c) for pair, c in zip(pairs, cost)}

    def snapshot(alive: list[int]) -> list[trimesh.Trimesh]:
        merged = [hulls[a] if a < len(hulls) else thin_hull(_clean_hull(points[a]), max_vertices)[0] for a in alive]
        return _order(merged)

    alive = list(range(len(points)))
    pair_cost = costs([(i, j) for a, i in enumerate(alive) for j in alive[a + 1 :] if near(i, j)])
    while wanted:
        if not pair_cost:
            pair_cost = costs([(i, j) for a, i in enumerate(alive) for j in alive[a + 1 :]])
        (i, j), _ = min(pair_cost.items(), key=lambda kv: (kv[1], kv[0]))
        joint = np.vstack([points[i], points[j]])
        ch = ConvexHull(joint)
        points.append(joint[ch.vertices])
        volumes.append(float(ch.volume))
        planes.append((ch.equations[:, :3], ch.equations[:, 3]))
        lo.append(np.minimum(lo[i], lo[j]))
        hi.append(np.maximum(hi[i], hi[j]))
        k = len(points) - 1
        alive = [a for a in alive if a not in (i, j)]
        pair_cost = {p: c for p, c in pair_cost.items() if i not in p and j not in p}
        pair_cost.update(costs([(a, k) for a in alive if near(a, k)]))
        alive.append(k)
        if len(alive) == wanted[0]:
            out[wanted.pop(0)] = snapshot(alive)
    return out


def _new_surface(joint: np.ndarray, planes_a: tuple[np.ndarray, np.ndarray],
                 planes_b: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Sample points ``(k, 3)`` on the hull of ``joint (n, 3)`` that lie outside both parts: face
    centroids and edge midpoints, where a joint hull bulges farthest from its parts (centroids
    alone ranked the pairs worse: a YCB bowl merged to 1.62 mm instead of 1.41)."""
    from scipy.spatial import ConvexHull

    tri = joint[ConvexHull(joint).simplices]
    pts = np.vstack([tri.mean(axis=1), 0.5 * (tri[:, 0] + tri[:, 1]), 0.5 * (tri[:, 1] + tri[:, 2]),
                     0.5 * (tri[:, 0] + tri[:, 2])])
    outside = np.minimum(*((pts @ n.T + o).max(axis=1) for n, o in (planes_a, planes_b)))
    return pts[outside > _INSIDE_EPS]


def _surface_distance(mesh: trimesh.Trimesh):  # noqa: ANN202 - a closure over an open3d scene
    """A function of points ``(k, 3)`` giving their signed distance to ``mesh`` (> 0 outside)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )

    def distance(pts: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(pts, dtype=np.float32))
        return scene.compute_signed_distance(q, nthreads=1).numpy().astype(np.float64)

    return distance


def thin_hull(hull: trimesh.Trimesh, max_vertices: int) -> tuple[trimesh.Trimesh, bool]:
    """The hull with at most ``max_vertices`` vertices; (hull, whether it changed).

    A hull over the cap keeps its six axis-extreme vertices (so the object's box is unchanged)
    and its vertices on the ground (so it rests as the pose stage laid it), plus farthest-point
    samples of the rest. The hull of a subset of its vertices lies inside it, so thinning never
    makes an object bigger. A thinned hull carries ``metadata["thinned"] = True``.
    """
    v = np.asarray(hull.vertices)
    if max_vertices <= 0 or len(v) <= max_vertices:
        return hull, False
    # The vertices the object rests on stay too: the pose stage laid a hull face flat on the
    # ground, and a thinned hull without it would tip onto a new face (a sphere rolls).
    ground = np.flatnonzero(v[:, 2] <= v[:, 2].min() + 1e-5)
    keep = list(dict.fromkeys(int(i) for i in (*v.argmin(axis=0), *v.argmax(axis=0), *ground)))
    d = np.min(np.linalg.norm(v[:, None, :] - v[keep][None, :, :], axis=2), axis=1)
    while len(keep) < max_vertices:
        i = int(np.argmax(d))
        keep.append(i)
        d = np.minimum(d, np.linalg.norm(v - v[i], axis=1))
    out = trimesh.convex.convex_hull(v[sorted(keep)])
    out.metadata["thinned"] = True
    return out, True


# A decimated vertex or face centre may lie this share of the largest extent off the full mesh
# (0.55 mm on a 5.5 cm object, a third of the 1.5 mm error budget).
_DECIMATE_TOLERANCE = 0.01


def decimate_solid(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh | None:
    """``mesh`` decimated for CoACD's input, or None when it has at most ``max_faces`` faces
    already or no decimation is faithful.

    Tries ``max_faces``, then twice and four times as many, and keeps the first that is a
    watertight, consistently wound solid whose every vertex and face centre lies within
    ``_DECIMATE_TOLERANCE`` of the full mesh's surface (the centres catch faces that cut
    across a curve between vertices that lie on it). CoACD's time grows with its input's
    size while its hulls depend on the shape: open3d's quadric decimation of 16k-face YCB scans
    to 2,000 faces stays within 0.3 mm of the surface on a 5.5 cm object. Thin walls and plates
    lose volume that way (a skillet lid 8%, a bowl 4%), so volume is only a loose sanity
    bound (20%); the hulls are always measured against the full mesh (``measure_error``).
    """
    if max_faces <= 0 or len(mesh.faces) <= max_faces:
        return None
    import open3d as o3d

    full = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )
    distance = _surface_distance(mesh)
    tolerance = _DECIMATE_TOLERANCE * float(np.max(mesh.extents))
    target = int(max_faces)
    while target < len(mesh.faces):
        om = full.simplify_quadric_decimation(target)
        # Not processed: merging vertices that decimation left at one position would join
        # surfaces it kept apart (non-manifold edges where a thin wall folded). Zero-area faces
        # stay too: dropping one opens the surface (the KIT glass bowl at every budget).
        out = trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=False)
        out.remove_unreferenced_vertices()
        if (len(out.faces) >= 4 and out.is_watertight and out.is_winding_consistent and out.volume > 0
                and abs(out.volume / float(mesh.volume) - 1.0) <= 0.2
                and float(np.abs(distance(np.vstack([out.vertices, out.triangles_center]))).max()) <= tolerance):
            return out
        target *= 2
        if target > 4 * int(max_faces):
            break
    return None


class _Job:
    """One object's ladder: the mesh in CoACD's frame, the time left, the attempt log."""

    def __init__(
        self,
        mesh: trimesh.Trimesh,
        source_rotation: np.ndarray | None,
        cfg: DecomposeConfig,
        seed: int,
        limit_mm: float,
        budget_s: float | None,
        memory_bytes: int | None = None,
    ):
        self.mesh = mesh
        self.cfg = cfg
        self.seed = seed
        self.limit_mm = limit_mm
        self.attempts: list[dict[str, Any]] = []
        self.budget = 2.0 * float(cfg.timeout_s) if budget_s is None else float(budget_s)
        self.cpu_used = 0.0
        self.memory_bytes = memory_bytes
        self.back: np.ndarray | None = None
        small = decimate_solid(mesh, int(cfg.input_faces))
        self.input_faces = len((small if small is not None else mesh).faces)
        src = small if small is not None else mesh
        verts = np.asarray(src.vertices, dtype=np.float64)
        self.rotated = False
        if source_rotation is not None:
            r = np.asarray(source_rotation, dtype=np.float64).reshape(3, 3)
            if not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
                raise ValueError("source_rotation is not a rotation matrix")
            if not np.array_equal(r, np.eye(3)):
                # mesh = R @ source, so the source frame is R^T @ mesh; hulls go back with R.
                verts = verts @ r
                self.back = r
                self.rotated = True
        self.verts = verts
        self.faces = np.asarray(src.faces)

    def work(self, rounding: str) -> trimesh.Trimesh:
        """The mesh as CoACD gets it for one rung."""
        v = self.verts
        if rounding == "float32":
            v = v.astype(np.float32).astype(np.float64)
        elif self.rotated:
            # Turned back, a face that was flat on an axis is off it by ~1e-17 m, and such
            # near-coplanar input made CoACD search for minutes (random_urdfs/003: over 180 s,
            # 0.7 s snapped to the grid).
            v = np.round(v, _SNAP_DECIMALS) + 0.0
        return trimesh.Trimesh(v, self.faces, process=False)

    def attempt(self, rung: Rung) -> _Candidate | None:
        label, params = rung.label, rung.params
        t0 = time.perf_counter()
        record: dict[str, Any] = {"label": label, "params": dict(params), "rounding": rung.rounding,
                                  "input_faces": self.input_faces}
        left = self.budget - self.cpu_used
        if left < 1.0:
            record.update(outcome="skipped: the decomposition CPU-time budget is spent", seconds=0.0)
            self.attempts.append(record)
            return None
        limit = float(self.cfg.timeout_s)
        if rung.role == "plain" and self.cfg.plain_timeout_s > 0:
            # A plain run that is still going past this has hung on its exact input (it
            # happens to about 2% of objects); the float32 retry is the cheaper way out.
            limit = min(limit, float(self.cfg.plain_timeout_s))
        timeout = min(limit, left)
        parts, outcome, cpu = run_coacd_measured(self.work(rung.rounding), params, timeout, label=label,
                                                 memory_bytes=self.memory_bytes)
        self.cpu_used += cpu
        record["outcome"] = outcome
        record["cpu_seconds"] = cpu
        cand = None
        if parts is not None:
            hulls, dropped = self._hulls(parts)
            if not hulls:
                record["outcome"] = f"no usable hulls ({len(parts)} degenerate parts)"
            elif len(hulls) > self.cfg.max_hulls:
                # Brought down to the cap and measured by cap(); measuring it here would be
                # wasted on hulls that are never written.
                record.update(hull_count=len(hulls), dropped_parts=dropped, outcome="ok, over the hull cap")
                cand = _Candidate(label, hulls, {})
            else:
                cand = self._measured(label, hulls, record)
                record["dropped_parts"] = dropped
        record["seconds"] = time.perf_counter() - t0
        self.attempts.append(record)
        return cand

    def _measured(self, label: str, hulls: list[trimesh.Trimesh], record: dict[str, Any],
                  flags: list[str] | None = None) -> _Candidate:
        """Measure ``hulls`` into ``record`` (its outcome says when over the limit)."""
        quality = measure_error(self.mesh, hulls, self.cfg.error_samples, self.seed)
        record.update(hull_count=len(hulls), **quality)
        if not _within(quality, self.limit_mm):
            record["outcome"] = f"over the error limit ({_score(quality):.3f} mm > {self.limit_mm:.3f} mm)"
        thinned = any(h.metadata.get("thinned") for h in hulls)
        return _Candidate(label, hulls, quality, [*(flags or []), *(["hulls_thinned"] if thinned else [])])

    def _over_counts(self) -> list[int]:
        """The hull counts past ``max_hulls`` a result may keep when it must (steps of 8)."""
        cap, hard = int(self.cfg.max_hulls), int(self.cfg.max_hulls_over_limit)
        return list(range(cap + 8, hard + 1, 8))

    def cap(self, cand: _Candidate) -> _Candidate:
        """Bring a result over ``max_hulls`` down to the cap by merging its hulls, the pairs
        that add the least error first (:func:`merge_hulls_at`); the hulls the merge had at
        the counts past the cap are kept for :meth:`over_cap`.

        Merging keeps the hulls where the shape needs them and costs no CoACD run. CoACD's own
        cap (``max_convex_hull``) was the first choice before pipeline 3; on the two meshes
        where both were measured it was slower and less accurate (a YCB bowl 1.49 mm against
        1.41, a KIT glass bowl 1.62 against 1.54; docs/collision.md).
        """
        max_hulls = int(self.cfg.max_hulls)
        t0 = time.perf_counter()
        record: dict[str, Any] = {"label": f"{cand.label}-merged", "params": {"max_hulls": max_hulls},
                                  "outcome": "ok", "merged_from": len(cand.hulls)}
        steps = merge_hulls_at(cand.hulls, [max_hulls, *self._over_counts()], self.cfg.max_hull_vertices,
                               self.mesh)
        merged = self._measured(record["label"], steps.pop(max_hulls), record, ["hulls_merged"])
        record["seconds"] = time.perf_counter() - t0
        self.attempts.append(record)
        # Counts past CoACD's own hull count all give its hulls: keep those once.
        merged.raw = cand.hulls
        merged.steps = {len(h): h for h in steps.values()}
        return merged

    def over_cap(self, cand: _Candidate) -> _Candidate | None:
        """The fewest hulls past ``max_hulls`` (up to ``max_hulls_over_limit``) at which a
        merged result is within the error limit, or None.

        The hulls come from the merge :meth:`cap` already ran, so this costs only their
        measurement. It is tried before the refinement: a few more hulls on the objects that
        need them cost less than another CoACD run on every such object (a hollow Lego brick:
        40 s of CoACD refinement still left it at 2.3 mm with 32 hulls; with 56 it is 1.28 mm).
        """
        t0 = time.perf_counter()
        for n in sorted(cand.steps or {}):
            record: dict[str, Any] = {"label": f"{cand.label}-{n}", "params": {"max_hulls": n},
                                      "outcome": "ok", "merged_from": len(cand.raw or [])}
            got = self._measured(record["label"], cand.steps[n], record, ["hulls_merged", "hulls_over_cap"])
            record["seconds"] = time.perf_counter() - t0
            self.attempts.append(record)
            if _within(got.quality, self.limit_mm):
                return got
        return None

    def _hulls(
        self, parts: list[tuple[np.ndarray, np.ndarray]]
    ) -> tuple[list[trimesh.Trimesh], int]:
        """CoACD's parts as clean hulls in the mesh's frame, clipped to its bounding box.

        A hull of the mesh's own points cannot leave its box, so whatever does is CoACD's
        remesh inflating it (CoACD issue #67); left in, it would change the object's size and
        lift it off the ground.
        """
        lo, hi = np.asarray(self.mesh.bounds[0]), np.asarray(self.mesh.bounds[1])
        hulls = []
        dropped = 0
        for v, _ in parts:
            pts = np.asarray(v, dtype=np.float64).reshape(-1, 3)
            if self.back is not None:
                pts = pts @ self.back.T
            try:
                h = _clip_to_box(_clean_hull(pts), lo, hi)
            except ValueError:
                dropped += 1
                continue
            if h.volume < _MIN_HULL_VOLUME:
                dropped += 1
                continue
            hulls.append(thin_hull(h, self.cfg.max_hull_vertices)[0])
        return _order(hulls), dropped


# Hull points less than this (m) outside a box side are left alone: far below any tolerance
# that matters, and cutting them off would leave qhull near-duplicate points.
_CLIP_EPS = 1e-7


def _clip_to_box(hull: trimesh.Trimesh, lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    """The part of a convex hull inside the box ``[lo, hi]``, exactly inside it (every vertex
    within the bounds); ValueError if nothing is left."""
    b = hull.bounds
    if (b[0] >= lo).all() and (b[1] <= hi).all():
        return hull
    out = hull
    try:
        for axis in range(3):
            for origin, sign in ((lo, 1.0), (hi, -1.0)):
                normal = np.zeros(3)
                normal[axis] = sign
                out = _clip_halfspace(out, normal, np.asarray(origin, dtype=np.float64))
    except ValueError:
        # Exact cutting failed on a degenerate case: fall back to clamping the vertices below,
        # which keeps the hull inside the box at the cost of being approximate near the cut.
        out = hull
    v = np.asarray(out.vertices)
    if (v < lo).any() or (v > hi).any():
        # What is left sticks out by under _CLIP_EPS (or the cut failed): clamp it, so the
        # collision box is exactly the mesh's box.
        out = _clean_hull(np.clip(v, lo, hi))
    return out


def _clip_halfspace(
    hull: trimesh.Trimesh, normal: np.ndarray, origin: np.ndarray
) -> trimesh.Trimesh:
    """A convex hull cut by the plane through ``origin``, keeping the side ``normal`` points to.

    The cut polytope is the hull of the vertices on the kept side plus the points where the
    hull's edges cross the plane, so no polygon capping is needed.
    """
    v = np.asarray(hull.vertices, dtype=np.float64)
    d = (v - origin) @ normal
    if d.min() >= -_CLIP_EPS:
        return hull
    if d.max() <= _CLIP_EPS:
        raise ValueError("the hull lies outside the box")
    inside = d > _CLIP_EPS
    on = np.abs(d) <= _CLIP_EPS
    edges = np.asarray(hull.edges_unique)
    da, db = d[edges[:, 0]], d[edges[:, 1]]
    crossing = ((da < -_CLIP_EPS) & (db > _CLIP_EPS)) | ((db < -_CLIP_EPS) & (da > _CLIP_EPS))
    ea, eb = edges[crossing, 0], edges[crossing, 1]
    t = (da[crossing] / (da[crossing] - db[crossing]))[:, None]
    cut = np.vstack([v[ea] + t * (v[eb] - v[ea]), v[on]])
    # Put the new points exactly on the plane, so the clipped side is flat.
    cut -= np.outer((cut - origin) @ normal, normal)
    return _clean_hull(np.vstack([v[inside], cut]))


def _clean_hull(points: np.ndarray) -> trimesh.Trimesh:
    """A closed, outward-wound convex hull of ``points (k, 3)``; ValueError if it is flat."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 4 or not np.isfinite(pts).all():
        raise ValueError(f"{len(pts)} points, need 4 finite ones")
    try:
        hull = trimesh.convex.convex_hull(pts)
    except Exception as e:  # qhull raises its own error types for flat input
        raise ValueError(f"qhull failed: {e}") from e
    if not hull.is_volume:
        # Near-coplanar input can leave qhull's triangulated output with zero-area facets that
        # trimesh drops, opening a hole; joggled input ("QJ") always gives a simplicial hull.
        # Built without trimesh's processing, which would merge the near-duplicate vertices
        # again and reopen the hole.
        from scipy.spatial import ConvexHull

        try:
            ch = ConvexHull(pts, qhull_options="QbB Pp QJ")
        except Exception as e:  # qhull raises its own error types for flat input
            raise ValueError(f"qhull failed: {e}") from e
        hull = trimesh.Trimesh(vertices=pts, faces=ch.simplices, process=False)
        hull.remove_unreferenced_vertices()
        hull.fix_normals()
    if not hull.is_volume or hull.volume <= 0:
        raise ValueError("the hull is flat" if hull.volume <= 0 else "qhull gave an open hull")
    return hull


def _order(hulls: list[trimesh.Trimesh]) -> list[trimesh.Trimesh]:
    """Hulls sorted by centroid (x, then y, then z) so the file order does not depend on how
    CoACD happened to emit them."""
    if len(hulls) < 2:
        return hulls
    keys = np.round(np.array([h.centroid for h in hulls]), 9)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    return [hulls[i] for i in order]


def _planes(hull: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Face planes of a convex hull: ``normals (f, 3)`` and ``offsets (f,)``, with
    ``normals @ p + offsets <= 0`` inside."""
    normals = np.asarray(hull.face_normals, dtype=np.float64)
    origins = np.asarray(hull.triangles[:, 0, :], dtype=np.float64)
    return normals, -np.einsum("ij,ij->i", normals, origins)


def _within(quality: dict[str, float], limit_mm: float) -> bool:
    return _score(quality) <= limit_mm


def _score(quality: dict[str, float]) -> float:
    # The largest miss, not its p95: a small part CoACD dropped covers well under 5% of the
    # surface, yet it changes the object's size and shape.
    return max(quality["p95_error_mm"], quality["miss_max_mm"])


def _stats(
    method: str,
    hulls: list[trimesh.Trimesh],
    quality: dict[str, float],
    attempts: list[dict[str, Any]],
    flags: list[str],
    start: float,
) -> dict[str, Any]:
    return {
        "method": method,
        "hull_count": len(hulls),
        "hull_volume_ratio": quality["hull_volume_ratio"],
        "p95_error_mm": quality["p95_error_mm"],
        "max_error_mm": quality["max_error_mm"],
        "miss_p95_mm": quality["miss_p95_mm"],
        "miss_max_mm": quality["miss_max_mm"],
        "attempts": attempts,
        "seconds": time.perf_counter() - start,
        "flags": sorted(set(flags)),
    }


def _check_solid(mesh: trimesh.Trimesh) -> None:
    if len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
        raise StageError("collision", "the mesh is empty or has non-finite vertices")
    if not mesh.is_watertight or mesh.volume <= 0:
        raise StageError(
            "collision",
            f"the mesh is not a watertight solid (watertight={mesh.is_watertight}, "
            f"volume={mesh.volume:.3g} m^3); repair must run first",
        )


def _sub_seed(seed: int, k: int) -> int:
    return (int(seed) * 1_000_003 + k) % (2**63)


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    # One CoACD per core: its OpenMP threads would fight the other workers for the cores.
    env["OMP_NUM_THREADS"] = "1"
    env[PARENT_ENV] = str(os.getpid())
    # The child must import this very package, also when it runs from a source tree.
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
    return env


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait()


def _tail(path: Path, limit: int = 300) -> str:
    try:
        text = path.read_text(errors="replace").strip()
    except OSError:
        return ""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return lines[-1][-limit:] if lines else ""
