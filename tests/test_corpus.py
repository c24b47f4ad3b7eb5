"""The bad-input corpus (tests/corpus.py) through one real `curate build`: every kind of damage
ends as a built object with its flag or note, or as a rejection naming the stage and the
reason; the build finishes, and the good objects beside the bad ones are built.

Run without root's file-access capabilities when the tests run as root, because root reads a
mode-000 file and the "unreadable file" kind would prove nothing otherwise; where that is
impossible the kind is left unchecked and the reason is printed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from corpus import MAX_FACES, make_corpus
from fswatch import OpenWatch

from curate.sources.roots import REASON

# kind -> ("built", flags the object must carry, source metadata it must carry)
#       | ("rejected", stage, words the reason must contain)
EXPECTED: dict[str, tuple] = {
    "good_box": ("built", set(), {}),
    "good_cylinder": ("built", set(), {}),
    "archive_good": ("built", set(), {}),
    "empty_file": ("rejected", "load", "file is empty"),
    "zero_faces": ("rejected", "load", "no triangle faces"),
    "nan_vertices": ("rejected", "load", "not finite"),
    "inf_vertices": ("rejected", "load", "not finite"),
    "float32_limit": ("rejected", "load", "near the float limit"),
    "float64_limit": ("rejected", "load", "near the float limit"),
    "truncated_stl": ("rejected", "load", "truncated binary STL"),
    "stl_count_mismatch": ("rejected", "load", "triangle count disagrees with its size"),
    "ascii_garbage": ("rejected", "load", "no triangle faces"),
    "ascii_garbage_obj": ("rejected", "load", "no triangle faces"),
    "ply_header_lies": ("rejected", "load", "the header lies"),
    "obj_missing_vertices": ("rejected", "load", "out of bounds"),
    "over_face_cap": ("rejected", "load", f"over the face cap ([limits] max_faces = {MAX_FACES})"),
    "zero_volume_plane": ("rejected", "repair", "no volume"),
    "collinear_points": ("rejected", "repair", "degenerate"),
    "non_manifold_edges": ("built", {"remeshed"}, {}),
    "self_intersection": ("built", {"remeshed"}, {}),
    "inverted_normals": ("built", {"normals_fixed"}, {}),
    "missing_mtl": ("built", set(), {"missing_files": ["nowhere.mtl"]}),
    "missing_texture": ("built", set(), {"missing_files": ["missing_texture.png"]}),
    "unicode_xml_name": ("built", set(), {}),
    "directory_named_like_mesh": ("rejected", "ingest", "a directory named like a mesh"),
    "unreadable_file": ("rejected", "load", "Permission denied"),
    "link_out_of_root": ("rejected", "ingest", REASON),
    "archive_traversal": ("rejected", "ingest", f"path traversal ('..') {REASON}"),
    "archive_absolute_path": ("rejected", "ingest", f"absolute path {REASON}"),
    "archive_link_out": ("rejected", "ingest", REASON),
    "archive_zip_bomb": ("rejected", "ingest", "zip bomb"),
}
# Tiny fragments around a body: dropped by repair (docs/manifest.md), checked on their own.
FRAGMENTS = "tiny_fragments"

RECIPE = """name = "corpus"
seed = 0
[[sources]]
kind = "folder"
path = "meshes"
[[sources]]
kind = "ycb"
path = "ycb"
extract_dir = "{cache}"
[limits]
max_faces = {max_faces}
[decompose]
# Cheap CoACD: the corpus is about failure handling, not hull quality.
timeout_s = 30
mcts_iterations = 20
resolution = 500
max_hulls = 8
"""


def _no_override() -> tuple[list[str], str | None]:
    """(command prefix that keeps root from reading mode-000 files, or why there is none).

    Root reads any file through the CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH capabilities;
    ``setpriv`` drops both from the build's bounding set, so it is still root (it can reach
    the interpreter under /root) but file modes apply to it. The prefix is probed first.
    """
    if os.geteuid() != 0:
        return [], None
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return [], "setpriv (util-linux) is not installed"
    prefix = [setpriv, "--bounding-set=-dac_override,-dac_read_search", "--"]
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "probe"
        f.write_text("x")
        f.chmod(0)
        probe = subprocess.run([*prefix, sys.executable, "-c", f"open({str(f)!r}).read()"],
                               capture_output=True, text=True)
    if "PermissionError" not in probe.stderr:
        return [], f"dropping the capabilities did not take ({probe.stderr.strip()[-200:] or 'read succeeded'})"
    return prefix, None


@pytest.fixture(scope="module")
def corpus_build(tmp_path_factory):
    base = tmp_path_factory.mktemp("corpus")
    kinds = make_corpus(base)
    (base / "corpus.toml").write_text(RECIPE.format(max_faces=MAX_FACES, cache=base / "cache"))
    prefix, why_not = _no_override()
    cmd = [*prefix, sys.executable, "-m", "curate.cli", "build", str(base / "corpus.toml"), "--out",
           str(base / "out" / "corpus.manifest.json"), "--store", str(base / "store"), "--workers", "2",
           "--no-progress"]
    with OpenWatch(base / "outside") as watch:
        proc = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                              timeout=900)
        opened = watch.opened()
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    manifest = json.loads((base / "out" / "corpus.manifest.json").read_bytes())
    return base, kinds, manifest, why_not, opened


def _outcomes(base: Path, kinds: dict[str, str], manifest: dict) -> dict[str, tuple]:
    by_path: dict[str, tuple] = {}
    for o in manifest["objects"]:
        out = ("built", o)
        by_path[o["source"]["path"]] = out
        if o["id"] == "ycb/011_banana":
            by_path[str(base / kinds["archive_good"])] = out
    for r in manifest["rejected"]:
        by_path[r["path"]] = ("rejected", r)
    got = {}
    for kind, rel in kinds.items():
        p = str(base / rel)
        got[kind] = by_path.get(p) or by_path.get(os.path.realpath(p))
    return got


def test_corpus_has_the_issue_kinds():
    assert len(EXPECTED) + 1 >= 25
    with tempfile.TemporaryDirectory() as d:
        kinds = make_corpus(Path(d))
    assert set(kinds) == {*EXPECTED, FRAGMENTS}


def test_every_bad_input_is_flagged_or_rejected_with_stage_and_reason(corpus_build):
    base, kinds, manifest, why_not, _ = corpus_build
    got = _outcomes(base, kinds, manifest)
    missing = [k for k, v in got.items() if v is None]
    assert not missing, f"kinds with no outcome in the manifest: {missing}"
    for kind, want in EXPECTED.items():
        status, item = got[kind]
        if kind == "unreadable_file" and why_not:
            print(f"unreadable_file not checked as unreadable: running as root and {why_not}")
            continue
        assert status == want[0], (kind, item if status == "rejected" else item["flags"])
        if status == "built":
            assert want[1] <= set(item["flags"]), (kind, item["flags"])
            for k, v in want[2].items():
                assert item["source"]["metadata"].get(k) == v, (kind, item["source"]["metadata"])
        else:
            assert item["stage"] == want[1], (kind, item)
            assert want[2] in item["reason"], (kind, item["reason"])
            # The rejection names the file: in its path, and for ingest and load in the reason too.
            assert os.path.realpath(item["path"]) == os.path.realpath(base / kinds[kind]), (kind, item)
            if item["stage"] == "load":
                assert Path(item["path"]).name in item["reason"], (kind, item["reason"])
    status, item = got[FRAGMENTS]
    # Dropped before scaling, so the body is built at the box size instead of failing verify.
    assert status == "built", item
    assert "fragments_dropped" in item["flags"] and item["repair"]["fragments_dropped"] == 3, item["flags"]
    assert max(item["extents_m"]) == pytest.approx(0.055, rel=1e-3)


def test_good_objects_beside_the_bad_are_built_and_valid(corpus_build):
    base, kinds, manifest, _, _ = corpus_build
    import xml.etree.ElementTree as ET

    ids = {o["id"] for o in manifest["objects"]}
    assert {"folder/good/box", "folder/good/cylinder", "ycb/011_banana"} <= ids
    for o in manifest["objects"]:
        urdf = (base / "out" / o["urdf"]).resolve()
        ET.parse(urdf)  # valid XML whatever the name held
    (uni,) = [o for o in manifest["objects"] if "日本" in o["id"]]
    assert ET.parse((base / "out" / uni["urdf"]).resolve()).getroot().get("name") == uni["name"]


def test_corpus_build_opens_nothing_outside(corpus_build):
    *_, opened = corpus_build
    assert opened == [], f"opened outside the roots: {opened}"
