"""Extract dataset archives (.tar/.tgz/.tar.bz2/.tar.xz, .zip, .7z) without trusting them.

Downloaded datasets arrive as archives (YCB ``.tgz`` per object, ABC ``.7z`` chunks). An archive
is refused, with an :class:`~curate.errors.ArchiveError` naming it and the member, when any
member

- has an absolute path, a drive letter, or a ``..`` component;
- is a symlink or hardlink whose target leaves the extraction root, or would be written
  through a link;
- is a device file, FIFO or socket;
- is larger than ``max_member_bytes``, or the members together exceed ``max_total_bytes``;
- decompresses at a ratio typical of zip bombs (``max_ratio``), per member where the format
  records compressed sizes (zip), and over the whole archive otherwise.

Every member is checked before anything is written, and the bytes actually written are
counted again while extracting, so an archive whose headers lie about sizes is stopped too.
Extraction goes to a temporary folder that is renamed into place only when complete, so a
cache folder that exists is always whole.
"""

from __future__ import annotations

import os
import posixpath
import re
import shutil
import stat
import tarfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from curate.errors import ArchiveError
from curate.fileio import sha256_file
from curate.sources.roots import REASON

ARCHIVE_SUFFIXES = (".tar.gz", ".tgz", ".tar.bz2", ".tbz2", ".tar.xz", ".txz", ".tar", ".zip", ".7z")
"""File name endings read as archives."""

_DRIVE = re.compile(r"^[A-Za-z]:")
_CHUNK = 1 << 20


@dataclass(frozen=True)
class ArchiveLimits:
    """Size limits an archive must respect before it is extracted."""

    max_member_bytes: int = 4 << 30
    """Largest uncompressed size of one member (4 GiB: bigger than any single dataset mesh)."""
    max_total_bytes: int = 64 << 30
    """Largest uncompressed size of all members together (64 GiB)."""
    max_ratio: float = 100.0
    """Largest uncompressed / compressed size ratio. Meshes and textures compress 1-10x;
    zip bombs reach 1000x and more."""
    ratio_min_bytes: int = 1 << 20
    """The ratio test applies only above this uncompressed size: tiny files of zeros compress
    extremely and are harmless."""
    max_members: int = 2_000_000
    """Most entries one archive may have."""


@dataclass(frozen=True)
class Member:
    """One archive entry, as its headers describe it.

    Attributes:
        name: normalised relative path inside the archive (POSIX separators).
        kind: ``"file"``, ``"dir"``, ``"symlink"``, ``"hardlink"`` or ``"other"``.
        size: declared uncompressed size in bytes.
        compressed: compressed size in bytes when the format records it per member, else None.
        target: link target for links ("" otherwise).
    """

    name: str
    kind: str
    size: int
    compressed: int | None = None
    target: str = ""


def archive_kind(path: Path) -> str | None:
    """``"tar"``, ``"zip"`` or ``"7z"`` from the file name, or None for a non-archive."""
    low = path.name.lower()
    if low.endswith(".zip"):
        return "zip"
    if low.endswith(".7z"):
        return "7z"
    if any(low.endswith(s) for s in ARCHIVE_SUFFIXES):
        return "tar"
    return None


def is_archive(path: Path) -> bool:
    """Whether ``path`` is a file whose name marks it as an archive this module reads."""
    return path.is_file() and archive_kind(path) is not None


def archive_stem(path: Path) -> str:
    """The file name without its archive ending (``002_master_chef_can_google_16k.tgz`` ->
    ``002_master_chef_can_google_16k``)."""
    low = path.name.lower()
    for s in ARCHIVE_SUFFIXES:
        if low.endswith(s):
            return path.name[: -len(s)]
    return path.stem




def default_cache_dir() -> Path:
    """Where archives are extracted by default: ``$CURATE_CACHE/extract``, else
    ``$XDG_CACHE_HOME/curate/extract``, else ``~/.cache/curate/extract``."""
    if os.environ.get("CURATE_CACHE"):
        return Path(os.environ["CURATE_CACHE"]).expanduser() / "extract"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "curate" / "extract"


def _err(archive: Path, member: str, reason: str) -> ArchiveError:
    return ArchiveError(f"{archive}: member {member!r}: {reason}")


def safe_name(archive: Path, raw: str) -> str:
    """The member name as a normalised relative POSIX path, or raise if it could escape.

    Returns "" for entries that name the root itself (``./``).
    """
    if "\x00" in raw:
        raise _err(archive, raw, "name contains a NUL byte")
    name = raw.replace("\\", "/")
    if name.startswith("/") or _DRIVE.match(name):
        raise _err(archive, raw, f"absolute path {REASON}")
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        raise _err(archive, raw, f"path traversal ('..') {REASON}")
    return "/".join(parts)


def _check_link(archive: Path, m: Member) -> None:
    """Refuse a link whose target, read lexically from the link's folder, leaves the root."""
    target = m.target.replace("\\", "/")
    if not target:
        raise _err(archive, m.name, f"{m.kind} without a target")
    if target.startswith("/") or _DRIVE.match(target):
        raise _err(archive, m.name, f"{m.kind} to an absolute path {m.target!r} {REASON}")
    base = posixpath.dirname(m.name) if m.kind == "symlink" else ""
    joined = posixpath.normpath(posixpath.join(base, target))
    if joined == ".." or joined.startswith("../"):
        raise _err(archive, m.name, f"{m.kind} target {m.target!r} {REASON} (the extraction folder)")


def _tar_members(archive: Path, tf: tarfile.TarFile) -> Iterator[Member]:
    for ti in tf:
        name = safe_name(archive, ti.name)
        if ti.isdir():
            yield Member(name, "dir", 0)
        elif ti.isreg():
            yield Member(name, "file", int(ti.size))
        elif ti.issym():
            yield Member(name, "symlink", 0, target=ti.linkname)
        elif ti.islnk():
            yield Member(name, "hardlink", 0, target=safe_name(archive, ti.linkname))
        else:
            what = "device file" if (ti.ischr() or ti.isblk()) else "FIFO" if ti.isfifo() else "special file"
            raise _err(archive, ti.name, f"{what} refused")


def _zip_kind(zi: zipfile.ZipInfo) -> str:
    # Unix attributes live in the high 16 bits; many writers set only permission bits there
    # (no file-type bits), which means a regular file.
    mode = (zi.external_attr >> 16) & 0xFFFF
    if zi.is_dir():
        return "dir"
    ftype = stat.S_IFMT(mode)
    if ftype == stat.S_IFLNK:
        return "symlink"
    if ftype not in (0, stat.S_IFREG, stat.S_IFDIR):
        return "other"
    return "file"


def list_members(archive: Path, limits: ArchiveLimits | None = None) -> list[Member]:
    """Every member of ``archive``, checked against ``limits`` and the path rules.

    Raises:
        ArchiveError: the archive is unreadable or unsafe (the message names the member).
    """
    limits = limits or ArchiveLimits()
    kind = archive_kind(archive)
    if kind is None:
        raise ArchiveError(f"{archive}: not an archive this tool reads ({', '.join(ARCHIVE_SUFFIXES)})")
    try:
        archive_bytes = max(archive.stat().st_size, 1)
    except OSError as e:
        raise ArchiveError(f"{archive}: cannot read ({e.strerror})") from e
    out: list[Member] = []
    total = 0

    def add(m: Member) -> None:
        nonlocal total
        if len(out) >= limits.max_members:
            raise _err(archive, m.name, f"more than {limits.max_members} members")
        if m.kind == "other":
            raise _err(archive, m.name, "special file refused")
        if m.kind in ("symlink", "hardlink"):
            _check_link(archive, m)
        if m.size > limits.max_member_bytes:
            raise _err(archive, m.name, f"{m.size} bytes exceeds the member limit of {limits.max_member_bytes}")
        if (
            m.compressed is not None
            and m.size > limits.ratio_min_bytes
            and m.size / max(m.compressed, 1) > limits.max_ratio
        ):
            raise _err(
                archive, m.name,
                f"compression ratio {m.size / max(m.compressed, 1):.0f}:1 exceeds {limits.max_ratio:.0f}:1 (zip bomb?)",
            )
        total += m.size
        if total > limits.max_total_bytes:
            raise _err(archive, m.name, f"archive total exceeds {limits.max_total_bytes} bytes")
        # Formats without per-member compressed sizes are judged on the running total, so a
        # bomb is stopped as soon as it is one (the tar stream is never fully inflated).
        if total > limits.ratio_min_bytes and total / archive_bytes > limits.max_ratio:
            raise _err(
                archive, m.name,
                f"archive inflates to {total / archive_bytes:.0f}x its size, over {limits.max_ratio:.0f}x (zip bomb?)",
            )
        out.append(m)

    try:
        if kind == "tar":
            with tarfile.open(archive, "r:*") as tf:
                for m in _tar_members(archive, tf):
                    add(m)
        elif kind == "zip":
            with zipfile.ZipFile(archive) as zf:
                for zi in zf.infolist():
                    name = safe_name(archive, zi.filename)
                    k = _zip_kind(zi)
                    target = zf.read(zi).decode("utf-8", "replace") if k == "symlink" and zi.file_size < 4096 else ""
                    add(Member(name, k, 0 if k == "dir" else zi.file_size, zi.compress_size, target))
        else:
            import py7zr

            with py7zr.SevenZipFile(archive, "r") as z:
                for fi in z.list():
                    name = safe_name(archive, fi.filename)
                    if fi.is_directory:
                        add(Member(name, "dir", 0))
                    elif fi.is_symlink:
                        # py7zr stores the target as the entry's data; read on extraction.
                        add(Member(name, "symlink", int(fi.uncompressed or 0), target="."))
                    else:
                        add(Member(name, "file", int(fi.uncompressed or 0)))
    except ArchiveError:
        raise
    except (tarfile.TarError, zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ArchiveError(f"{archive}: unreadable archive ({e})") from e
    except Exception as e:  # py7zr raises its own exception types for corrupt archives
        if type(e).__module__.startswith("py7zr"):
            raise ArchiveError(f"{archive}: unreadable 7z archive ({e})") from e
        raise
    return out


class _Sink:
    """Counts bytes written against the member's declared size and the archive total."""

    def __init__(self, archive: Path, name: str, limit: int, budget: list[int]):
        self.archive, self.name, self.limit, self.budget = archive, name, limit, budget
        self.written = 0

    def take(self, n: int) -> None:
        self.written += n
        self.budget[0] -= n
        if self.written > self.limit:
            raise _err(self.archive, self.name, f"inflates past its declared {self.limit} bytes")
        if self.budget[0] < 0:
            raise _err(self.archive, self.name, "archive inflates past its declared total size")


def _inside(root_real: str, p: str) -> bool:
    return p == root_real or p.startswith(root_real + os.sep)


def _prepare(archive: Path, root: Path, name: str) -> Path:
    """The output path for ``name``, creating parents, refusing any write through a link."""
    out = root / name
    root_real = os.path.realpath(root)
    parent_real = os.path.realpath(out.parent)
    if not _inside(root_real, parent_real):
        raise _err(archive, name, f"would be written through a link: {REASON}")
    out.parent.mkdir(parents=True, exist_ok=True)
    if os.path.islink(out):
        raise _err(archive, name, "would overwrite a link")
    if out.is_dir():
        raise _err(archive, name, "a folder of the same name exists")
    if out.exists():
        out.unlink()
    return out


def _copy(archive: Path, src: BinaryIO, out: Path, sink: _Sink) -> None:
    # 0o666, as open() asks for: the user's umask decides the mode, not the archive.
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
    with os.fdopen(fd, "wb") as dst:
        while True:
            block = src.read(_CHUNK)
            if not block:
                break
            sink.take(len(block))
            dst.write(block)


def _symlink(archive: Path, root: Path, name: str, target: str) -> None:
    out = _prepare(archive, root, name)
    root_real = os.path.realpath(root)
    resolved = os.path.realpath(os.path.join(os.path.realpath(out.parent), target))
    if target.startswith("/") or not _inside(root_real, resolved):
        raise _err(archive, name, f"symlink target {target!r} {REASON} (the extraction folder)")
    os.symlink(target, out)


def _extract_into(archive: Path, kind: str, members: list[Member], root: Path) -> None:
    declared = {m.name: m for m in members}
    budget = [sum(m.size for m in members)]
    for m in members:
        if m.kind == "dir":
            d = root / m.name
            if not _inside(os.path.realpath(root), os.path.realpath(d.parent)):
                raise _err(archive, m.name, f"would be written through a link: {REASON}")
            d.mkdir(parents=True, exist_ok=True)
    if kind == "tar":
        with tarfile.open(archive, "r:*") as tf:
            for ti in tf:
                name = safe_name(archive, ti.name)
                m = declared.get(name)
                if m is None or not ti.isreg():
                    continue
                src = tf.extractfile(ti)
                if src is None:
                    raise _err(archive, ti.name, "cannot read member data")
                # The header's own size, not the last same-named member's: tar may repeat names.
                with src:
                    _copy(archive, src, _prepare(archive, root, name), _Sink(archive, name, int(ti.size), budget))
        links = [m for m in members if m.kind in ("symlink", "hardlink")]
        for m in links:
            if m.kind == "symlink":
                _symlink(archive, root, m.name, m.target)
            else:
                src_path = root / m.target
                if not src_path.is_file() or os.path.islink(src_path):
                    raise _err(archive, m.name, f"hardlink to {m.target!r}, which is not a file in the archive")
                # A copy, not a link: a hard link would tie the cache to the archive's inode games.
                shutil.copyfile(src_path, _prepare(archive, root, m.name), follow_symlinks=False)
    elif kind == "zip":
        with zipfile.ZipFile(archive) as zf:
            for zi in zf.infolist():
                name = safe_name(archive, zi.filename)
                m = declared[name] if name in declared else None
                if m is None or m.kind == "dir":
                    continue
                if m.kind == "symlink":
                    _symlink(archive, root, name, m.target)
                    continue
                with zf.open(zi) as src:
                    _copy(archive, src, _prepare(archive, root, name), _Sink(archive, name, m.size, budget))
    else:
        _extract_7z(archive, members, root, budget)


def _extract_7z(archive: Path, members: list[Member], root: Path, budget: list[int]) -> None:
    import py7zr
    from py7zr.io import Py7zIO, WriterFactory

    by_out: dict[str, Member] = {}
    for m in members:
        if m.kind != "dir":
            by_out[os.path.normpath(str((root / m.name).absolute()))] = m

    class Writer(Py7zIO):
        def __init__(self, filename: str):
            key = os.path.normpath(os.path.abspath(filename))
            m = by_out.get(key)
            if m is None:
                raise _err(archive, filename, "entry not in the checked member list")
            self.m = m
            self.sink = _Sink(archive, m.name, max(m.size, 4096) if m.kind == "symlink" else m.size, budget)
            self.link_target = bytearray()
            self.fh = None
            if m.kind == "file":
                out = _prepare(archive, root, m.name)
                fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o666)
                self.fh = os.fdopen(fd, "wb")

        def write(self, s: bytes | bytearray) -> int:
            self.sink.take(len(s))
            if self.fh is not None:
                self.fh.write(s)
            else:
                self.link_target.extend(s)
            return len(s)

        def read(self, size: int | None = None) -> bytes:
            return b""

        def seek(self, offset: int, whence: int = 0) -> int:
            return 0

        def flush(self) -> None:
            if self.fh is not None:
                self.fh.flush()

        def size(self) -> int:
            return self.sink.written

        def close(self) -> None:
            if self.fh is not None:
                self.fh.close()
                self.fh = None
            elif self.m.kind == "symlink" and not os.path.lexists(root / self.m.name):
                target = bytes(self.link_target).decode("utf-8", "replace")
                _check_link(archive, Member(self.m.name, "symlink", 0, target=target))
                _symlink(archive, root, self.m.name, target)

    class Factory(WriterFactory):
        def __init__(self) -> None:
            self.writers: list[Writer] = []

        def create(self, filename: str) -> Py7zIO:
            w = Writer(filename)
            self.writers.append(w)
            return w

    factory = Factory()
    try:
        with py7zr.SevenZipFile(archive, "r") as z:
            z.extractall(path=root, factory=factory)
    except ArchiveError:
        raise
    except Exception as e:
        if type(e).__module__.startswith("py7zr") or isinstance(e, (OSError, EOFError, ValueError)):
            raise ArchiveError(f"{archive}: unreadable 7z archive ({e})") from e
        raise
    finally:
        for w in factory.writers:
            if w.fh is not None:
                w.fh.close()
    for w in factory.writers:
        w.close()


def extract(archive: Path, dest: Path, limits: ArchiveLimits | None = None) -> Path:
    """Check every member of ``archive``, then extract it into ``dest`` (created; must not exist).

    The members go to a temporary sibling folder first, renamed to ``dest`` when complete.

    Returns:
        ``dest``.

    Raises:
        ArchiveError: the archive is unsafe or unreadable (nothing is left behind).
    """
    archive = Path(archive)
    dest = Path(dest)
    kind = archive_kind(archive)
    members = list_members(archive, limits)
    if dest.exists():
        raise ArchiveError(f"{archive}: destination {dest} already exists")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        assert kind is not None  # list_members has refused non-archives
        _extract_into(archive, kind, members, tmp)
        try:
            os.rename(tmp, dest)
        except OSError:
            # Another process finished the same extraction first: keep theirs.
            if not dest.is_dir():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def extract_cached(archive: Path, cache_dir: Path | None = None, limits: ArchiveLimits | None = None) -> Path:
    """Extract ``archive`` once into ``<cache_dir>/<sha256 of the archive>`` and return that folder.

    The folder name is the archive's content hash, so a re-downloaded (changed) archive is
    extracted again and an unchanged one never is.
    """
    archive = Path(archive)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    try:
        digest = sha256_file(archive)
    except OSError as e:
        raise ArchiveError(f"{archive}: cannot read ({e.strerror})") from e
    dest = cache / digest
    if dest.is_dir():
        return dest
    return extract(archive, dest, limits)
