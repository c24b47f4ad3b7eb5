"""Recipe dataclasses, read from TOML.

A recipe says which meshes to take and how to turn them into objects. Every field has a
default taken from the paper (Pin-pression gripper, ACM TOG 2025) or from measurements on this
kind of machine (see ``shared/MEASUREMENTS.md``); a recipe only names what it changes.

Example::

    name = "default"
    seed = 0
    limit = 48

    [[sources]]
    kind = "pybullet"
    include = ["random_urdfs/*/*.obj"]

    [normalize]
    box_size_m = 0.055
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from curate.errors import RecipeError


@dataclass
class SourceConfig:
    """One ``[[sources]]`` entry: a dataset root read by a registered ingestor."""

    kind: str
    """Registered ingestor name (``curate sources`` lists them), e.g. ``"ycb"``."""
    path: str = ""
    """Dataset root, relative to the recipe file or absolute. ``$VARS`` and ``~`` are expanded.
    Empty means the ingestor's own default (only ``pybullet`` and ``procedural`` have one)."""
    include: list[str] = field(default_factory=list)
    """Glob patterns on the record's path relative to the root; empty means everything."""
    exclude: list[str] = field(default_factory=list)
    """Glob patterns removed after ``include``."""
    limit: int = 0
    """Keep at most this many records of this source, in id order (0 = no limit)."""
    options: dict[str, Any] = field(default_factory=dict)
    """Ingestor-specific settings (every other key of the table), e.g. ``variant`` for YCB or
    ``units`` for ``folder``. Each ingestor documents its own."""

    def resolved_path(self, base: Path | None) -> Path | None:
        """The root as an absolute path, or None when the recipe leaves it to the ingestor."""
        if not self.path:
            return None
        p = Path(os.path.expandvars(os.path.expanduser(self.path)))
        if not p.is_absolute() and base is not None:
            p = base / p
        return p.resolve()


@dataclass
class NormalizeConfig:
    """``[normalize]``: size, mass and contact properties every object gets."""

    box_size_m: float = 0.055
    """Largest side of the axis-aligned box in the resting pose, metres (paper: 5.5 cm)."""
    mass_kg: float = 0.05
    """Object mass, kg (paper: 50 g), from a uniform density over the solid's volume."""
    lateral_friction: float = 0.2
    """Lateral (Coulomb) friction written into the URDF. PyBullet multiplies it by the other body's."""
    rolling_friction: float = 0.001
    """Rolling friction written into the URDF (paper: 0.001)."""
    spinning_friction: float = 0.0
    """Torsional friction written into the URDF (the paper does not set one)."""
    stable_pose_min_probability: float = 0.0
    """Stable poses below this quasi-static probability are not drawn (0 keeps all)."""


@dataclass
class RepairConfig:
    """``[repair]``: how hard to try before a mesh is rejected."""

    max_hole_edges: int = 64
    """Holes bounded by at most this many edges are filled directly; larger ones go to the fallback."""
    fallback: str = "manifold"
    """Robust fallback for meshes that stay invalid: ``manifold`` (manifold3d hull-free union),
    ``voxel`` (voxel remesh), or ``none`` to reject instead."""
    voxel_pitch_fraction: float = 1 / 96
    """Voxel size of the voxel fallback, as a fraction of the largest extent."""
    max_faces: int = 200_000
    """Meshes above this many faces are decimated before repair (keeps the stage bounded)."""
    fragment_share: float = 0.01
    """Separate parts smaller than this share of the whole are stray fragments and are dropped
    before scaling (flag ``fragments_dropped``). The share is of the volume when every piece
    is closed, else of the surface area. 0 keeps every fragment."""
    touch_tolerance: float = 0.02
    """Pieces whose convex hulls come within this distance, as a fraction of the mesh's largest
    extent, touch or interlock and form one part (one rigid body); farther ones are separate
    parts. 0.02 is 1.1 mm on a 55 mm object: pybullet's random_urdfs, boxes meant as one
    object, leave gaps of up to 0.93% of their extent between boxes (random_086)."""
    parts: str = "split"
    """What to do with a mesh of several separate large parts (a print plate): ``split`` makes
    each part its own object (``<id>#1``, ``#2``, ... by decreasing size, all in one duplicate
    group), ``largest`` keeps only the largest part (flag ``parts_dropped``), ``keep`` keeps
    them all as one rigid body (flag ``multi_body``), ``reject`` rejects the mesh."""


@dataclass
class DecomposeConfig:
    """``[decompose]``: CoACD collision decomposition, run in a killable child process."""

    threshold: float = 0.05
    """CoACD concavity threshold (smaller = more, tighter hulls)."""
    max_error_mm: float = 1.5
    """Largest collision error a decomposition may have to be accepted, in mm at the normalised
    size: ``max(p95 overshoot, largest miss)`` (``curate.mesh.decompose.measure_error``). A
    result over it is refined (CoACD again at half the threshold, hulls merged back to
    ``max_hulls`` where merging costs least). 0 = ``threshold`` times the largest extent
    (2.75 mm on a 5.5 cm object), the limit before pipeline 3."""
    input_faces: int = 2000
    """CoACD gets the mesh decimated to at most this many faces (open3d quadric decimation,
    kept only if it stays a watertight solid within 1% of the volume); the error is still
    measured against the full mesh. CoACD's time grows with its input: a 16k-face YCB scan
    took 2.5-4x as long as its 2,000-face decimation, for the same hulls (docs/collision.md).
    0 = no decimation."""
    max_hulls: int = 32
    """Hulls an object normally has at most; CoACD's parts past it are merged, the pairs that
    add the least error first."""
    max_hulls_over_limit: int = 64
    """When a result merged to ``max_hulls`` is over ``max_error_mm``, the merge may stop
    earlier, at the fewest hulls (``max_hulls`` + 8, + 16, ..., up to this many) that are within
    it (flag ``hulls_over_cap``), before any refinement is run: a hollow Lego brick needs 56.
    0 or ``max_hulls`` = never more than ``max_hulls``."""
    timeout_s: float = 180.0
    """CPU-time limit of one CoACD attempt, in CPU seconds of its child process (killed past
    it); all attempts of one object together get twice this. CPU time, not wall-clock time,
    so a loaded machine does not cut an attempt short and change a fresh build's bytes. A
    child that stops using CPU (a deadlock) is killed after ten times this in wall-clock time."""
    plain_timeout_s: float = 60.0
    """CPU-time limit of the first (plain) CoACD run, in CPU seconds; the retries get
    ``timeout_s``. The plain run either finishes well inside it or hangs on its exact input:
    over the 810 objects of a cold ``paper_embedded`` build, the slowest run that finished took
    27 s, and 15 hung until the 180 s limit (68% of the build's CoACD time) before the float32
    retry finished in about a second. 0 = ``timeout_s``."""
    preprocess_resolution: int = 30
    """CoACD remesh resolution; 30 is 4-5x faster than the default 50 at 0.9-1.5 mm p95 error."""
    resolution: int = 1000
    """CoACD sampling resolution for the concavity measure."""
    mcts_iterations: int = 60
    """CoACD tree-search iterations (measured: 1.4-3.6x faster than 150 with similar hulls)."""
    mcts_nodes: int = 10
    """CoACD tree-search children per node."""
    mcts_max_depth: int = 2
    """CoACD tree-search depth."""
    convex_tolerance: float = 0.005
    """A mesh whose volume is within this fraction of its hull's is taken as convex and skips CoACD."""
    error_samples: int = 4000
    """Surface samples used to measure the hull-to-mesh distance error."""
    max_hull_vertices: int = 128
    """Hulls with more vertices are thinned to this many (farthest-point, extremes kept): ray
    tests and contacts cost grow with hull vertices (a 3,600-vertex hull made rays 20x dearer)."""


@dataclass
class LimitsConfig:
    """``[limits]``: resource caps per object, so one bad or huge file cannot stall or sink a build.

    A cap that is not hit changes nothing. ``object_timeout_s`` and ``max_memory_mb`` depend on
    the machine, so an object rejected by them is not stored: the next build tries it again.
    ``max_faces`` depends only on the file, so its rejection is stored like any other (its value
    is part of the store key when it differs from the default).
    """

    max_faces: int = 5_000_000
    """Meshes with more faces than this are rejected at load, before any processing (0 = no
    cap). Binary STL and PLY headers are checked before the file is parsed. Distinct from
    ``[repair] max_faces``, which decimates meshes that are merely large."""
    object_timeout_s: float = 3600.0
    """Wall-clock limit of one object in its worker process, all stages together (0 = none);
    past it the object is rejected at the stage that was running. Checked between Python
    operations: a native call in progress finishes first (CoACD has its own CPU limit)."""
    max_memory_mb: int = 16384
    """Address space one object may add to its worker process, in MiB (0 = none): while the
    object is built, ``RLIMIT_AS`` is the worker's size (libraries already loaded) plus this,
    and an allocation past it rejects the object. Each CoACD child is capped at this plus
    1 GiB for its own interpreter."""


@dataclass
class PointcloudConfig:
    """``[pointcloud]``: the surface point cloud stored with each object."""

    n_points: int = 1024
    """Points per cloud (with normals), in the object frame."""
    oversample: int = 8
    """Uniform samples drawn per output point before farthest-point sampling."""


@dataclass
class VerifyConfig:
    """``[verify]``: the PyBullet drop test every object must pass."""

    settle_s: float = 1.5
    """Simulated seconds of the drop."""
    max_drift_m: float = 0.004
    """Largest xy drift of the COM allowed during the drop, metres."""
    max_rotation_deg: float = 8.0
    """Largest rotation allowed during the drop, degrees."""
    extent_tolerance: float = 0.01
    """Allowed relative error of the largest extent against ``box_size_m`` (1%)."""
    max_penetration_m: float = 0.002
    """Deepest ground penetration allowed at rest, metres."""


@dataclass
class SplitConfig:
    """``[split]``: train/test sizes (issue #4). Counts win over ``test_fraction`` when given."""

    train: int = 446
    """Objects in ``train`` (paper: 446). Scaled down with a warning when the pool is smaller."""
    test: int = 97
    """Objects in ``test`` (paper: 97)."""
    test_fraction: float | None = None
    """If set, the share of the pool that goes to test, instead of the counts."""
    challenge_in_train: bool = False
    """Allow challenge-set objects in ``train`` (the paper keeps them unseen)."""
    unseen_per_dataset: bool = False
    """Also build ``unseen:<dataset>`` evaluation sets from objects left out of train/test."""
    holdout_datasets: list[str] = field(default_factory=list)
    """Datasets kept out of train/test entirely; their objects go to ``unseen:<dataset>``."""
    dataset_tags: bool = False
    """Tag every object with its source dataset's name (``ycb``, ``kit``, ...), so that
    ``--split tag:ycb`` selects one dataset and every table can give a row per dataset."""


@dataclass
class ChallengeConfig:
    """``[challenge]``: sizes and thresholds of the Chal-H / Chal-T sets (issue #4)."""

    chal_h: int = 50
    """Size of Chal-H (flat), paper: 50."""
    chal_t: int = 58
    """Size of Chal-T (inclined / tetrahedron-like), paper: 58."""
    flat_ratio: float = 0.25
    """Chal-H: thickness over largest extent at or below this is flat."""
    flat_height_ratio: float = 0.3
    """Chal-H: resting height over largest extent at or below this is lying flat."""
    incline_deg: float = 20.0
    """Chal-T: a side-facing normal tilted from horizontal by more than this is inclined."""
    incline_share: float = 0.45
    """Chal-T: share of side area that must be inclined."""
    tetra_max_planes: int = 6
    """Chal-T: hulls with at most this many dominant planar faces are tetrahedron-like."""
    tetra_min_plane_share: float = 0.9
    """Chal-T: the dominant planar faces must cover at least this share of the hull's area."""
    tetra_max_opposed: float = 0.5
    """Chal-T: at most this share of hull area may face an opposite face (a box has 1.0)."""
    procedural_fill: bool = False
    """Fill a set with procedural shapes when the pool lacks candidates (objects of kind
    ``procedural`` then serve only as this reserve, never in train/test)."""


@dataclass
class DedupConfig:
    """``[dedup]``: exact and near-duplicate grouping (issue #4)."""

    enabled: bool = True
    """Group duplicates at all."""
    descriptor_threshold: float = 0.04
    """Largest total-variation distance between two shape descriptors (D2 and radial histograms
    of the normalised point clouds) for a candidate pair. Resampled copies measured <= 0.02."""
    chamfer_threshold: float = 0.01
    """Largest aligned point-to-plane chamfer distance, as a fraction of the box size, to confirm
    a pair. Resampled, rotated, rescaled copies measured <= 0.0062; most distinct shapes >= 0.019."""
    hausdorff_ratio: float = 1.3
    """Largest 99th-percentile point-to-point distance after alignment, over the clouds' mean
    point spacing, to confirm a pair (both tests must pass). Copies measured 0.88-0.92; distinct
    shapes that pass the chamfer test (two box assemblies, two tetrahedra) 1.56-4.2."""


@dataclass
class Recipe:
    """A whole recipe file."""

    name: str = "default"
    """Manifest name; the default output is ``manifests/<name>.manifest.json``."""
    seed: int = 0
    """Root seed: every random choice is derived from it and the object's id."""
    limit: int = 0
    """Keep at most this many records over all sources, in recipe order (0 = all)."""
    sources: list[SourceConfig] = field(default_factory=list)
    """The ``[[sources]]`` entries."""
    normalize: NormalizeConfig = field(default_factory=NormalizeConfig)
    repair: RepairConfig = field(default_factory=RepairConfig)
    decompose: DecomposeConfig = field(default_factory=DecomposeConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    pointcloud: PointcloudConfig = field(default_factory=PointcloudConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    challenge: ChallengeConfig = field(default_factory=ChallengeConfig)
    dedup: DedupConfig = field(default_factory=DedupConfig)
    path: Path | None = None
    """The recipe file (None for a recipe made on the command line)."""
    sha256: str = ""
    """sha256 of the recipe file's bytes ("" for a command-line recipe)."""

    @property
    def base_dir(self) -> Path:
        """Folder that relative source paths are resolved against."""
        return self.path.parent if self.path is not None else Path.cwd()


_SECTIONS: dict[str, type] = {
    "normalize": NormalizeConfig,
    "repair": RepairConfig,
    "decompose": DecomposeConfig,
    "limits": LimitsConfig,
    "pointcloud": PointcloudConfig,
    "verify": VerifyConfig,
    "split": SplitConfig,
    "challenge": ChallengeConfig,
    "dedup": DedupConfig,
}


def _build_section(cls: type, table: dict[str, Any], where: str) -> Any:
    if not isinstance(table, dict):
        raise RecipeError(f"{where}: expected a table, got {type(table).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise RecipeError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return cls(**table)


def _build_source(table: dict[str, Any], where: str) -> SourceConfig:
    if "kind" not in table:
        raise RecipeError(f"{where}: every [[sources]] entry needs a 'kind'")
    known = {"kind", "path", "include", "exclude", "limit"}
    opts = {k: v for k, v in table.items() if k not in known and k != "options"}
    opts.update(table.get("options", {}))
    src = SourceConfig(
        kind=str(table["kind"]),
        path=str(table.get("path", "")),
        include=list(table.get("include", [])),
        exclude=list(table.get("exclude", [])),
        limit=int(table.get("limit", 0)),
        options=opts,
    )
    return src


def recipe_from_dict(data: dict[str, Any], path: Path | None = None, sha256: str = "") -> Recipe:
    """Build a Recipe from parsed TOML, rejecting unknown keys with the file name."""
    where = str(path) if path else "<recipe>"
    top = {"name", "seed", "limit", "sources", *_SECTIONS}
    unknown = sorted(set(data) - top)
    if unknown:
        raise RecipeError(f"{where}: unknown top-level key(s) {', '.join(unknown)}")
    kwargs: dict[str, Any] = {}
    for key in ("name", "seed", "limit"):
        if key in data:
            kwargs[key] = data[key]
    for key, cls in _SECTIONS.items():
        if key in data:
            kwargs[key] = _build_section(cls, data[key], f"{where} [{key}]")
    kwargs["sources"] = [
        _build_source(s, f"{where} [[sources]] #{i + 1}") for i, s in enumerate(data.get("sources", []))
    ]
    return Recipe(path=path, sha256=sha256, **kwargs)


def load_recipe(path: str | Path) -> Recipe:
    """Read a recipe TOML file.

    Raises:
        RecipeError: the file is missing, is not TOML, or has unknown keys.
    """
    p = Path(path).resolve()
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise RecipeError(f"{path}: cannot read recipe ({e.strerror})") from e
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise RecipeError(f"{path}: not valid TOML ({e})") from e
    return recipe_from_dict(data, path=p, sha256=hashlib.sha256(raw).hexdigest())


# Repair settings added after stores were in use: in the key only away from their defaults,
# so objects built before them keep their keys (their output is unchanged at the defaults
# unless the mesh has separate parts, see docs/manifest.md).
_LATE_REPAIR_FIELDS = ("fragment_share", "touch_tolerance", "parts")


def _repair_params(cfg: RepairConfig) -> dict[str, Any]:
    params = dataclasses.asdict(cfg)
    for name in _LATE_REPAIR_FIELDS:
        if params[name] == getattr(RepairConfig, name):
            del params[name]
    return params


def stage_params(recipe: Recipe) -> dict[str, Any]:
    """The recipe settings that change what one object's stages produce (part of its store key).

    Split, challenge and dedup settings act on the whole set, not on one object, so they are
    left out: changing them re-tags without re-building.
    """
    params = {
        "normalize": dataclasses.asdict(recipe.normalize),
        "repair": _repair_params(recipe.repair),
        "decompose": dataclasses.asdict(recipe.decompose),
        "pointcloud": dataclasses.asdict(recipe.pointcloud),
        "verify": dataclasses.asdict(recipe.verify),
    }
    # Only the face cap decides an object's outcome from its file alone; the time and memory
    # caps are never stored. Left out at its default, so keys made before it existed hold.
    if recipe.limits.max_faces != LimitsConfig.max_faces:
        params["limits"] = {"max_faces": recipe.limits.max_faces}
    return params
