"""What the toolkit writes gets the mode the user's umask gives, as ``open()``/``mkdir()`` would,
although the atomic writes go through ``mkstemp``/``mkdtemp`` (0600 files, 0700 folders)."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest

from curate import fileio
from curate.build.store import RESULT_FILE, Store
from curate.evaluation.metrics import episode_result, make_table, write_table
from curate.manifest import write_manifest


@pytest.fixture(params=[0o022, 0o077], ids=["umask022", "umask077"])
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    """Run the test under the umask of the parameter, restoring the old one after it."""
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def plain_modes(folder: Path) -> tuple[int, int]:
    """The modes ``open()`` and ``mkdir()`` give a new file and folder here and now."""
    (folder / "plain.txt").write_text("x")
    (folder / "plain.d").mkdir()
    return mode(folder / "plain.txt"), mode(folder / "plain.d")


def test_current_umask_reads_without_changing_it(umask: int, monkeypatch: pytest.MonkeyPatch):
    assert fileio.current_umask() == umask
    assert fileio.file_mode() == 0o666 & ~umask and fileio.dir_mode() == 0o777 & ~umask

    # Without /proc the fallback sets and restores the umask; it must leave it as it was.
    def no_proc(*args, **kwargs):
        raise OSError("no /proc here")

    monkeypatch.setattr(fileio, "open", no_proc, raising=False)
    assert fileio.current_umask() == umask
    assert os.umask(umask) == umask


def test_atomic_write_and_temp_dir_take_the_umask(umask: int, tmp_path: Path):
    want_file, want_dir = plain_modes(tmp_path)
    assert (want_file, want_dir) == (0o666 & ~umask, 0o777 & ~umask)
    out = tmp_path / "sub" / "model.onnx"
    fileio.atomic_write_bytes(out, b"bytes")
    assert out.read_bytes() == b"bytes" and mode(out) == want_file
    # Replacing an existing file gives the same mode, and leaves no temporary file behind.
    fileio.atomic_write_bytes(out, b"again")
    assert mode(out) == want_file and [p.name for p in out.parent.iterdir()] == ["model.onnx"]
    assert mode(fileio.make_temp_dir(tmp_path, prefix="t.")) == want_dir


def test_manifest_store_entry_and_eval_table_modes(umask: int, tmp_path: Path):
    want_file, want_dir = plain_modes(tmp_path)

    manifest = tmp_path / "manifests" / "small.manifest.json"
    write_manifest(manifest, {"name": "small", "objects": [], "rejected": []})
    assert mode(manifest) == want_file

    store = Store(tmp_path / "store")
    key = "ab" * 32
    with store.staging(key) as staged:
        (staged / "mesh.obj").write_text("v 0 0 0\n")
        final = store.commit(key, staged, {"status": "failed", "error": "test"})
    assert final == store.object_dir(key)
    assert mode(final) == want_dir and mode(final / RESULT_FILE) == want_file
    assert mode(final / "mesh.obj") == want_file
    assert store.get(key)["status"] == "failed"

    info = {"object_id": "ycb/o0", "dataset": "ycb", "success": True, "Q1": 0.2, "T_grasp": 1.0,
            "T_lift": 2.0, "mode": "GwL"}
    table = make_table([episode_result(info, episode=0, seed=0, steps=3, episode_return=0.0)],
                       policy="passive", manifest="small", split="all", seed=0)
    for path in write_table(table, tmp_path / "eval" / "table.json"):
        assert mode(path) == want_file, path
    assert mode(tmp_path / "eval") == want_dir
