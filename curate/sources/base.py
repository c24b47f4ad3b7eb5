"""Source records and the Ingestor base class.

An ingestor knows one dataset's real folder layout, its version, licence, units and up-axis,
and yields one :class:`SourceRecord` per object. Everything downstream (the pipeline, the
manifest) sees only records; no stage ever looks at a dataset's layout.
"""

from __future__ import annotations

import abc
import dataclasses
import fnmatch
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

# Metres per unit, for the unit names recipes and ingestors use.
UNIT_SCALE: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "in": 0.0254,
    "ft": 0.3048,
    # Undeclared units: the pipeline rescales to box_size_m anyway, so the value only affects
    # the recorded original size. Treated as metres.
    "unknown": 1.0,
}


def unit_scale(units: str) -> float:
    """Metres per file unit for a unit name (``"mm"`` -> 0.001)."""
    try:
        return UNIT_SCALE[units]
    except KeyError:
        raise ValueError(f"unknown units {units!r}; known: {', '.join(UNIT_SCALE)}") from None


@dataclass(frozen=True)
class SourceRecord:
    """One object as a dataset ships it, before any processing.

    Attributes:
        id: unique, stable id within a build, ``"<dataset>/<local id>"``; seeds its random pose.
        name: human-readable name (``"011_banana"``).
        dataset: the ingestor kind that produced it (``"ycb"``).
        path: the main mesh file (absolute).
        files: other files the mesh references (MTL, textures), absolute; they are hashed
            into the store key, so editing a texture rebuilds the object.
        units: unit name of the mesh coordinates (a key of ``UNIT_SCALE``).
        up_axis: ``"z"`` or ``"y"``; y-up meshes are turned to z-up at load.
        license: the licence terms of this object, as the dataset states them.
        category: the dataset's category for it, if any.
        metadata: dataset metadata worth keeping in the manifest (JSON-serialisable).
        rel_path: path relative to the source root, used by include/exclude globs.
        scale: metres per file unit when the source states a factor rather than a unit name
            (pybullet_data URDFs scale their OBJs by e.g. 0.015); overrides ``units``.
        roots: the folders this record's files must stay inside (the source root, the
            archive extraction cache), set by :meth:`Ingestor.records`; the pipeline refuses
            any open outside them while it reads the sources (:mod:`curate.sources.roots`).
            Empty for a record made by hand, which turns that guard off.
        part: which separate part of the mesh this record stands for (1 = the largest), set
            by the build under ``[repair] parts = "split"``; None for the whole mesh.
    """

    id: str
    name: str
    dataset: str
    path: Path
    files: tuple[Path, ...] = ()
    units: str = "m"
    up_axis: str = "z"
    license: str = "unknown"
    category: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)
    rel_path: str = ""
    scale: float | None = None
    roots: tuple[Path, ...] = field(default=(), compare=False)
    part: int | None = None

    @property
    def unit_scale(self) -> float:
        """Metres per unit of ``path``."""
        return self.scale if self.scale is not None else unit_scale(self.units)


@dataclass(frozen=True)
class Skipped:
    """A file the ingestor saw and did not turn into a record, with the reason."""

    path: str
    reason: str


class Ingestor(abc.ABC):
    """Base class of a dataset reader. Subclass, set the class attributes, implement ``scan``,
    and decorate with :func:`curate.sources.registry.register`.

    Class attributes:
        NAME: the ``kind`` recipes use.
        VERSION: version of the dataset release this reader understands.
        LICENSE: the dataset's licence terms (per object where the data says otherwise).
        UNITS: unit name of the meshes as shipped.
        UP_AXIS: ``"z"`` or ``"y"``.
        LAYOUT: the folder layout expected, quoted in errors when the root does not match.
        HOMEPAGE: where the dataset comes from.
    """

    NAME: ClassVar[str] = ""
    VERSION: ClassVar[str] = ""
    LICENSE: ClassVar[str] = "unknown"
    UNITS: ClassVar[str] = "m"
    UP_AXIS: ClassVar[str] = "z"
    LAYOUT: ClassVar[str] = ""
    HOMEPAGE: ClassVar[str] = ""
    OPTIONS: ClassVar[dict[str, str]] = {}
    """Recipe options this ingestor accepts, name -> description."""
    PATH_OPTIONS: ClassVar[tuple[str, ...]] = ()
    """Options that name a file or folder outside the dataset (a metadata folder, a taxonomy
    file): the user named them, so they are roots too (relative ones are taken from the root)."""

    def __init__(self, root: Path | None, options: dict[str, Any] | None = None):
        self.root = root
        self.options = dict(options or {})
        unknown = sorted(set(self.options) - set(self.OPTIONS))
        if unknown:
            from curate.errors import RecipeError

            raise RecipeError(
                f"source kind {self.NAME!r}: unknown option(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(self.OPTIONS)) or 'none'}"
            )
        self.skipped: list[Skipped] = []

    @abc.abstractmethod
    def scan(self) -> Iterator[SourceRecord]:
        """Yield every record under the root, appending files it passes over to ``skipped``.

        Raises:
            LayoutError: the root does not look like this dataset (the message quotes LAYOUT).
        """

    def skip(self, path: Path | str, reason: str) -> None:
        """Record a file that was seen and not ingested."""
        self.skipped.append(Skipped(str(path), reason))

    def extract_archives(
        self, root: Path, name_of: Callable[[Path], str | None], misnamed: str | None = None
    ) -> Iterator[tuple[Path, str, Path]]:
        """``(archive, name, extracted folder)`` for the downloaded archives directly under
        ``root``, extracted safely into the cache (option ``extract_dir``; none when option
        ``archives`` is false).

        ``name_of`` maps an archive to the object or chunk name it holds, or None when it is
        not one of this dataset's; such archives are skipped with ``misnamed`` as the reason
        (silently when it is None). A refused archive is skipped with the reason, so one bad
        download never stops the others.
        """
        from curate.errors import ArchiveError
        from curate.sources.safe_archive import extract_cached, is_archive

        if not self.options.get("archives", True):
            return
        cache = self.options.get("extract_dir")
        for p in sorted(root.iterdir()):
            if not is_archive(p):
                continue
            name = name_of(p)
            if name is None:
                if misnamed:
                    self.skip(p, misnamed)
                continue
            try:
                out = extract_cached(p, Path(cache).expanduser() if cache else None)
            except ArchiveError as e:
                self.skip(p, f"archive refused: {e}")
                continue
            yield p, name, out

    def allowed_roots(self) -> list[Path]:
        """The folders every file of this source must resolve inside: the root and, for
        ingestors that read archives, the extraction cache. Subclasses with a default root
        (pybullet, procedural) add it."""
        out = [self.root] if self.root is not None else []
        if "extract_dir" in self.OPTIONS:
            from curate.sources.safe_archive import default_cache_dir

            cache = self.options.get("extract_dir")
            out.append(Path(cache).expanduser() if cache else default_cache_dir())
        for name in self.PATH_OPTIONS:
            if self.options.get(name):
                q = Path(str(self.options[name])).expanduser()
                out.append(q if q.is_absolute() or self.root is None else self.root / q)
        return [Path(os.path.realpath(p)) for p in out]

    def records(
        self, include: list[str] | None = None, exclude: list[str] | None = None, limit: int = 0
    ) -> list[SourceRecord]:
        """All records, filtered by globs on ``rel_path``, sorted by id, cut to ``limit``.

        The scan runs inside :func:`curate.sources.roots.guard`, so it cannot open anything
        outside :meth:`allowed_roots`, and a record whose mesh or referenced files resolve
        outside them is skipped with the reason "leaves the source root". Every record
        returned carries the roots, which the pipeline guards again when it reads the files.
        Sorting makes the result independent of directory listing order, which differs
        between filesystems.
        """
        from curate.sources.roots import escape_reason, guard

        roots = self.allowed_roots()
        with guard(roots):
            recs = sorted(self.scan(), key=lambda r: r.id)
        seen: dict[str, Path] = {}
        out = []
        for r in recs:
            rel = r.rel_path or r.path.name
            if include and not any(fnmatch.fnmatch(rel, g) for g in include):
                continue
            if exclude and any(fnmatch.fnmatch(rel, g) for g in exclude):
                continue
            why = next(filter(None, (escape_reason(p, roots) for p in (r.path, *r.files))), None) if roots else None
            if why:
                self.skip(self.root / r.rel_path if self.root is not None and r.rel_path else r.path, why)
                continue
            r = dataclasses.replace(r, roots=tuple(roots))
            if r.id in seen:
                # Two files of one layout claim one id: the first (in path order) keeps it.
                self.skip(r.path, f"duplicate record id {r.id!r}: already taken by {seen[r.id]}")
                continue
            seen[r.id] = r.path
            out.append(r)
        if limit > 0:
            out = out[:limit]
        return out

    @classmethod
    def describe(cls) -> dict[str, str]:
        """The facts ``curate sources`` prints."""
        return {
            "kind": cls.NAME,
            "version": cls.VERSION,
            "license": cls.LICENSE,
            "units": cls.UNITS,
            "up_axis": cls.UP_AXIS,
            "layout": cls.LAYOUT,
        }


MESH_EXTENSIONS = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf", ".dae", ".npz")
"""File extensions the load stage reads."""
