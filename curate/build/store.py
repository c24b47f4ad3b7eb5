"""Content-addressed object store.

Each processed object lives in ``<store>/objects/<key[:2]>/<key>/`` with a ``result.json`` that
says what the pipeline produced (an entry or a rejection) and the files it wrote. The key hashes
everything that can change the result: the source bytes (main file and every referenced file),
the stage parameters, the seed-derived orientation, the pipeline version and the tool versions.
So a rebuild with nothing changed recomputes nothing, and a build killed half-way resumes from
the objects already stored.

Writes are atomic: a result is built in ``<store>/tmp/`` and renamed into place in one step, so a
reader never sees a half-written object, and a kill leaves only a stale temporary folder behind.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

from curate.fileio import atomic_write_bytes, make_temp_dir, sha256_file  # noqa: F401 - re-exported

RESULT_FILE = "result.json"


def default_store() -> Path:
    """``$CURATE_STORE``, else ``$XDG_CACHE_HOME/curate/store``, else ``~/.cache/curate/store``.

    Outside the repository on purpose: built objects are large, shared between recipes, and
    must never be committed.
    """
    env = os.environ.get("CURATE_STORE")
    if env:
        return Path(env).expanduser().resolve()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return (Path(cache) / "curate" / "store").resolve()


DISTRIBUTIONS = {"open3d": ("open3d", "open3d-cpu")}
"""The distributions that install a tool's module, where there are several."""


@lru_cache(maxsize=1)
def tool_versions() -> dict[str, str]:
    """Versions of everything that shapes an object; part of every key and of the manifest."""
    from importlib import metadata

    import curate

    out = {"curate": curate.__version__, "pipeline": curate.PIPELINE_VERSION}
    for name in ("trimesh", "open3d", "coacd", "pybullet", "manifold3d", "numpy", "scipy"):
        out[name] = "absent"
        # open3d's CPU-only build is another distribution of the same module and version
        # (pyproject.toml); its objects come out byte-identical, so it shares the key.
        for dist in DISTRIBUTIONS.get(name, (name,)):
            try:
                out[name] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    return out


def object_key(source_hashes: list[str], params: dict[str, Any], orientation_seed: int) -> str:
    """The store key: sha256 over the sources, parameters, orientation seed and tool versions."""
    doc = {
        "sources": source_hashes,
        "params": params,
        "orientation_seed": orientation_seed,
        "tools": tool_versions(),
    }
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


INTEGRITY_KEY = "integrity"
"""Key of ``result.json`` holding the sha256 of the rest of the document."""


def _result_digest(result: dict[str, Any]) -> str:
    blob = json.dumps({k: v for k, v in result.items() if k != INTEGRITY_KEY}, sort_keys=True,
                      separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def _files_match(odir: Path, entry: dict[str, Any]) -> bool:
    """Whether every file named in ``entry`` matches its sha256 in ``entry["checksums"]``."""
    sums = entry.get("checksums") or {}
    names = {role: entry.get(role) for role in ("urdf", "visual", "pointcloud")}
    names.update({f"collision[{i}]": c for i, c in enumerate(entry.get("collision") or [])})
    for role, name in names.items():
        if name is None:
            continue
        want = sums.get(role)
        try:
            if want is None or sha256_file(odir / name) != want:
                return False
        except OSError:
            return False
    return True


class Store:
    """A content-addressed folder of processed objects.

    Attributes:
        root: the store folder (created on first use).
    """

    def __init__(self, root: Path | str | None = None):
        self.root = Path(root).expanduser().resolve() if root else default_store()

    def object_dir(self, key: str) -> Path:
        """Where the object with ``key`` lives (it may not exist yet)."""
        return self.root / "objects" / key[:2] / key

    def get(self, key: str) -> dict[str, Any] | None:
        """The stored result for ``key``, or None when it was never completed or fails its
        hashes.

        A result is used only when ``result.json`` matches its own ``integrity`` hash (written
        by :meth:`commit`; results stored before it existed have none) and every file the
        entry lists matches its sha256 in ``checksums``. Anything else (disk trouble, a hand
        edit, a file truncated by a crash of the machine) is treated as missing, so the object
        is rebuilt, never used.
        """
        return self._read(self.object_dir(key))

    @staticmethod
    def _read(odir: Path) -> dict[str, Any] | None:
        try:
            doc = json.loads((odir / RESULT_FILE).read_bytes())
        except (OSError, ValueError):
            return None
        if not isinstance(doc, dict):
            return None
        want = doc.pop(INTEGRITY_KEY, None)
        if want is not None and want != _result_digest(doc):
            return None
        if doc.get("status") == "ok" and not _files_match(odir, doc.get("entry", {})):
            return None
        return doc

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive lock on ``key`` so two builds never compute the same object at once."""
        d = self.root / "locks"
        d.mkdir(parents=True, exist_ok=True)
        with open(d / f"{key}.lock", "w") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    @contextlib.contextmanager
    def staging(self, key: str) -> Iterator[Path]:
        """A fresh temporary folder to build ``key`` in; removed unless committed."""
        tmp_root = self.root / "tmp"
        tmp_root.mkdir(parents=True, exist_ok=True)
        # Renamed into place on commit, so it must carry the umask's folder mode already.
        tmp = make_temp_dir(tmp_root, prefix=f"{key[:12]}.")
        try:
            yield tmp
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def commit(self, key: str, staged: Path, result: dict[str, Any]) -> Path:
        """Write ``result.json`` into ``staged`` and rename it into place atomically.

        If another process committed the same key first, its (identical) result is kept.
        """
        doc = {**result, INTEGRITY_KEY: _result_digest(result)}
        data = json.dumps(doc, sort_keys=True, indent=1).encode()
        atomic_write_bytes(staged / RESULT_FILE, data)
        final = self.object_dir(key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists() and self._read(final) is None:
            # A stored entry that fails its hashes: moved aside (one rename, so a reader sees
            # the old folder or none) and replaced. The caller holds the key's lock.
            bad = self.root / "tmp" / f"{key[:12]}.failed-hash.{os.getpid()}"
            os.rename(final, bad)
            shutil.rmtree(bad, ignore_errors=True)
        try:
            os.rename(staged, final)
        except OSError:
            if self._read(final) is None:
                raise
        return final

    def clean_tmp(self) -> int:
        """Remove temporary folders left by killed builds; returns how many were removed."""
        tmp_root = self.root / "tmp"
        n = 0
        if tmp_root.is_dir():
            for p in tmp_root.iterdir():
                shutil.rmtree(p, ignore_errors=True)
                n += 1
        return n
