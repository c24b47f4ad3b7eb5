"""Imprint fingers (curate.sim.fingers, docs/fingers.md): the design, the store, the bench rows,
the logs, the MJCF export and the gallery, on the primitive box of tests/simkit.py.

One module-scoped build (the box's pair: about 2 s of CoACD) serves every test; the tests that
need more objects build them on the spot into their own folders.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from simkit import cache_env, primitive_manifest

from curate.errors import CurateError
from curate.sim.fingers import FingerConfig, find_pair, finger_key, imprint_pair
from curate.sim.fingers.build import imprint_split
from curate.sim.fingers.imprint import (
    FingerStore,
    carve,
    object_hulls_at_design,
    store_for,
)
from curate.sim.gripper import GripperSpec, gripper_urdf, jaw_box, wsg50_urdf


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The primitive manifest with the box's pair (split ``test``) built; the cylinder's not."""
    root = tmp_path_factory.mktemp("fingers")
    mp = cache_env(root / "cache")
    manifest = primitive_manifest(root / "prim")
    results = imprint_split(manifest, "test")
    yield manifest, results
    mp.__exit__(None, None, None)


def _box(manifest: Path) -> dict:
    return next(o for o in json.loads(manifest.read_text())["objects"] if o["id"] == "simkit/box")


def test_the_block_is_the_bench_jaw():
    spec = GripperSpec(kind="wsg50")
    for j, s in ((0, 1.0), (1, -1.0)):
        centre, size = jaw_box(spec, j)
        assert size * 1000 == pytest.approx([30.0, 23.0, 73.0])
        # The same box the WSG50's URDF gives jaw j, in its link frame.
        link = wsg50_urdf(spec).split(f'<link name="jaw_{j}">')[1].split("</link>")[0]
        got = re.search(r'<collision><origin xyz="([^"]+)"[^>]*/><geometry><box size="([^"]+)"', link)
        assert np.array(got.group(1).split(), float) == pytest.approx(centre)
        assert np.array(got.group(2).split(), float) == pytest.approx(size)
        assert centre[1] == pytest.approx(s * 0.0115)


def test_flat_grippers_are_byte_identical():
    """No finger meshes: the URDF and MJCF texts of the bench's grippers are those before the
    fingers existed (sha256 of the texts of commit b696ea8), so every existing row simulates
    the same."""
    from curate.sim.env import EnvConfig
    from curate.sim.mjcf import gripper_mjcf

    want = {
        "wsg50": ("c7a492bdfeb5b6f598c362abfa9d4ed75630586b89aeea9d411489ccc8f58985",
                  "082734896bc240749aa9a30c9d72fc0a722c9a657339d11474b2b164d210274d"),
        "wsg50-f2f": ("69355e5f10f9c045f8a00830eaa1fff84f29c33fdbe35e2af1f31c90c13a08a3",
                      "f7d5891eb7224af90fe646e04ce201a4f54edf75e858f4d109b997bca2ae4a0a"),
        "pin": ("df7fdc5d34dfec2a4e2580247521c55fb38cb63e463f8bede8669c93b7c05921",
                "755106f413800c513062928deb9c50d22417195f7557fd8b222557a9a35f78a3"),
    }
    cfgs = {"wsg50": EnvConfig(gripper="wsg50"), "pin": EnvConfig(),
            "wsg50-f2f": EnvConfig(gripper="wsg50", force_mode="total", force_n=1.0)}
    for name, cfg in cfgs.items():
        spec = cfg.gripper_spec()
        got = (hashlib.sha256(gripper_urdf(spec).encode()).hexdigest(),
               hashlib.sha256(gripper_mjcf(spec).encode()).hexdigest())
        assert got == want[name], name


def test_finger_has_the_objects_imprint_at_the_clearance(built):
    manifest, results = built
    (r,) = results
    assert r.status == "ok" and not r.cached
    box = _box(manifest)
    jaws = r.doc["entry"]["jaws"]
    spec = GripperSpec(kind="wsg50")
    hulls = object_hulls_at_design(box, manifest, FingerConfig())
    for j, jaw in enumerate(jaws):
        s = 1.0 if j == 0 else -1.0
        finger = trimesh.load(r.folder / jaw["visual"], force="mesh")
        block = float(np.prod(jaw_box(spec, j)[1]))
        assert finger.is_watertight and len(finger.split(only_watertight=False)) == 1
        # A cavity: the 40 mm box reaches 17 mm into the 23 mm block over its whole width.
        assert finger.volume < 0.5 * block
        assert jaw["cavity_volume_m3"] == pytest.approx(block - finger.volume)
        # The object, at its bench start pose in this jaw's frame, is outside the finger and at
        # least the clearance away from it; the finger closed until it is that far (not more).
        pts = np.concatenate([trimesh.convex.convex_hull(h).sample(1500, seed=j) for h in hulls])
        pts = pts - np.array([0.0, s * jaw["face_offset_m"], 0.0])
        d = -trimesh.proximity.signed_distance(finger, pts)  # trimesh: positive inside
        assert d.min() >= 0.001 - 2e-5
        assert d.min() <= 0.001 + 2e-4
        assert jaw["clearance"]["visual_mm"] >= 1.0 - 0.02
        # The collision hulls (CoACD's) and their measured error.
        assert jaw["collision"] and jaw["collision_stats"]["max_error_mm"] < 1.5
        assert jaw["collision_stats"]["hull_count"] == len(jaw["collision"])
    urdf = (r.folder / "pair.urdf").read_text()
    assert "finger_0_hull_000.obj" in urdf and "finger_1.obj" in urdf and "<box" in urdf  # palm bridge


def test_key_and_warm_rebuild(built, monkeypatch):
    manifest, results = built
    box = _box(manifest)
    k = finger_key(box, FingerConfig())
    assert k == results[0].key
    assert finger_key(box, FingerConfig(yaw_deg=15)) != k
    assert finger_key(box, FingerConfig(clearance_mm=2)) != k
    assert finger_key({**box, "key": "0" * 64}, FingerConfig()) != k
    before = {p.name: p.stat().st_mtime_ns for p in results[0].folder.iterdir()}

    import curate.sim.fingers.imprint as im

    def boom(*a, **k):
        raise AssertionError("a warm rebuild recomputed a pair")

    monkeypatch.setattr(im, "_design_one", boom)
    again = imprint_split(manifest, "test", workers=1)
    assert [r.cached for r in again] == [True] and again[0].doc == results[0].doc
    assert {p.name: p.stat().st_mtime_ns for p in results[0].folder.iterdir()} == before
    store = store_for(manifest)
    assert isinstance(store, FingerStore) and store.get(k) is not None


def test_carve_rejects_what_leaves_no_finger(monkeypatch):
    spec = GripperSpec(kind="wsg50")
    centre, size = jaw_box(spec, 0)
    slab = trimesh.creation.box(extents=[0.1, 0.1, 0.01], transform=trimesh.transformations.translation_matrix(centre))
    with pytest.raises(CurateError, match="falls apart into 2 pieces"):
        carve(0, [slab], spec)
    everything = trimesh.creation.box(extents=size * 2, transform=trimesh.transformations.translation_matrix(centre))
    with pytest.raises(CurateError, match="nothing is left"):
        carve(0, [everything], spec)

    def broken(*a, **k):
        raise RuntimeError("manifold says no")

    monkeypatch.setattr(trimesh.boolean, "difference", broken)
    with pytest.raises(CurateError, match="the boolean failed .*manifold says no"):
        carve(0, [slab], spec)


def test_bad_object_is_rejected_and_others_kept(tmp_path):
    """A manifest with a good box and two objects that leave no finger: each rejected with its
    reason (stored: a rerun does not retry it), the box's pair built."""
    from curate.cli import main

    manifest = primitive_manifest(tmp_path / "prim")
    doc = json.loads(manifest.read_text())
    box = next(o for o in doc["objects"] if o["id"] == "simkit/box")
    (tmp_path / "prim" / "garbage.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 1\n")
    broken = {**box, "id": "simkit/broken", "key": "b" * 64, "collision": ["garbage.obj"], "split": "test"}
    # An object wider than the open jaws cannot be imprinted.
    big = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    big.export(tmp_path / "prim" / "huge.obj")
    huge = {**box, "id": "simkit/huge", "key": "c" * 64, "collision": ["huge.obj"], "split": "test"}
    doc["objects"] = sorted([*doc["objects"], broken, huge], key=lambda o: o["id"])
    manifest.write_text(json.dumps(doc))
    res = {r.object_id: r for r in imprint_split(manifest, "test")}
    assert res["simkit/box"].status == "ok"
    assert res["simkit/broken"].status == "rejected" and "garbage.obj" in res["simkit/broken"].reason
    assert res["simkit/huge"].status == "rejected" and "does not fit between the open jaws" in res["simkit/huge"].reason
    stored = find_pair(huge, manifest)
    assert stored is not None and stored.status == "rejected" and stored.cached
    # The command says so per object, and a rerun reads all three back.
    assert main(["fingers", "imprint", str(manifest), "--split", "test"]) == 0
    from curate.sim.fingers import require_pair

    with pytest.raises(CurateError, match=r"simkit/huge: its imprint fingers \(yaw 0 deg, clearance 1 mm\) were rejected"):
        require_pair(huge, manifest)
    # A stored file that fails its hash is not used: the pair counts as missing and is rebuilt.
    ok = res["simkit/box"]
    (ok.folder / "finger_0_hull_000.obj").write_text("v 0 0 0\n")
    assert find_pair(box, manifest) is None
    again = imprint_pair(box, manifest)
    assert again.status == "ok" and not again.cached


def test_imprint_policy_holds_the_box_at_8_n_and_its_log_replays(built, tmp_path):
    from curate.episodes.reader import iter_messages
    from curate.episodes.replay import replay
    from curate.evaluation.eval import evaluate, with_policy_settings
    from curate.policies import get_policy
    from curate.sim.env import PinPressionEnv

    manifest, _ = built
    pol = get_policy("imprint")
    cfg = with_policy_settings(None, pol)
    assert (cfg.gripper, cfg.fingers, cfg.drive_force()) == ("wsg50", "imprint", pytest.approx(8.0))
    table, results = evaluate(manifest, "test", pol, log_dir=tmp_path / "logs", progress=False)
    assert table["policy"] == "imprint" and results[0]["success"] and results[0]["object_id"] == "simkit/box"
    env = PinPressionEnv(manifest, split="test", config=cfg)
    env.reset(seed=0, options={"object": "simkit/box"})
    assert len(env.episode_spec.finger_meshes) == 2 and env.episode_spec.pin_force_n == pytest.approx(8.0)
    env.close()
    (log,) = sorted((tmp_path / "logs").glob("*.mcap"))
    ids = [e["id"] for _, _, _, m in iter_messages(log, ["/scene"]) for e in m["entities"]]
    assert ids == ["object", "finger_0", "finger_1"]
    report = replay(log)
    assert report.matches, report


def test_imprint_f2f_is_wsg50_f2f_with_the_fingers():
    from curate.evaluation.eval import with_policy_settings
    from curate.policies import get_policy

    f2f = with_policy_settings(None, get_policy("wsg50-f2f"))
    imp = with_policy_settings(None, get_policy("imprint-f2f"))
    import dataclasses

    assert dataclasses.replace(imp, fingers="") == f2f
    assert imp.drive_force() == pytest.approx(1.0) and imp.fingers == "imprint"


def test_eval_names_the_object_without_fingers(built, capsys):
    from curate.cli import main

    manifest, _ = built
    assert main(["eval", "--manifest", str(manifest), "--split", "train", "--policy", "imprint",
                 "--no-log", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "object simkit/cylinder has no imprint fingers" in err and "curate fingers imprint" in err


def test_exported_pair_loads_in_mujoco_with_its_object(built, tmp_path):
    import mujoco

    from curate.export.mjcf import export_manifest

    manifest, results = built
    res = export_manifest(manifest, tmp_path / "mj")
    assert res.fingers == ["simkit_box-fingers.xml"]  # the cylinder has no pair
    m = mujoco.MjModel.from_xml_path(str(res.out_dir / res.fingers[0]))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0  # open jaws, the object on the floor
    for j in (0, 1):
        d.ctrl[m.actuator(f"jaw_{j}").id] = 0.055
    for _ in range(400):
        mujoco.mj_step(m, d)
    design = 0.055 - results[0].doc["entry"]["jaws"][0]["face_offset_m"]
    for j in (0, 1):
        q = d.qpos[m.joint(f"jaw_{j}").qposadr[0]]
        # The fingers slid onto the box and stopped on it about the clearance past the design
        # pose: the cavity fits the object it was cut from.
        assert design < q < design + 0.0015
    names = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for c in d.contact[:d.ncon] for g in (c.geom1, c.geom2)}
    assert any(n.startswith("jaw_0_hull") for n in names) and any(n.startswith("jaw_1_hull") for n in names)


def test_gallery_shows_the_pair_beside_its_object(built, tmp_path):
    from curate.sets.gallery import write_gallery

    manifest, _ = built
    page = write_gallery(manifest, tmp_path / "gal").read_text()
    box = page.split('data-id="simkit/box"')[1].split("</figure>")[0]
    assert 'class="fingers"' in box and "imprint fingers: yaw 0 deg, clearance 1 mm" in box
    cyl = page.split('data-id="simkit/cylinder"')[1].split("</figure>")[0]
    assert "fingers" not in cyl
    png = re.search(r'class="fingers" src="([^"]+)"', box).group(1)
    assert (tmp_path / "gal" / png).stat().st_size > 1000
    shutil.rmtree(tmp_path / "gal")
