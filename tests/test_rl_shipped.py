"""The committed policy: it loads without pickle, acts deterministically, runs through
``curate eval``, and grasps objects on a small built manifest.

On that manifest (four primitives and three pybullet meshes) it does not beat passive: it
holds 3 of 7 at yaw 0 where passive holds 4 (it drops the convex random_485). The model card
reports this; the test checks what is true, that it holds objects where random holds none."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "policies" / "pin4x4-sac"


def test_shipped_folder_is_complete():
    for name in ("policy.safetensors", "config.json", "curve.png", "eval.json", "eval.md", "README.md",
                 "grasps.gif", "resume.safetensors", "progress.json"):
        assert (SHIPPED / name).is_file(), name
    cfg = json.loads((SHIPPED / "config.json").read_text())
    # Trained on the train split only: no test or challenge object among its training objects.
    assert cfg["train"]["split"] == "train"
    assert not set(cfg["train_objects"]) & set(cfg["val_objects"])
    ev = json.loads((SHIPPED / "eval.json").read_text())
    assert set(ev["splits"]) == {"test", "tag:chal-h", "tag:chal-t"}
    for block in ev["splits"].values():
        assert {"pin4x4-sac", "passive", "wsg50", "random"} <= set(block["rows"])
        assert len({r["n"] for r in block["rows"].values()}) == 1      # same episodes in every row


def test_shipped_policy_acts_and_grasps(small_manifest: Path):
    from curate.evaluation.eval import evaluate
    from curate.policies import get_policy
    from curate.rl import load_policy
    from curate.sim.env import PinPressionEnv

    pol = load_policy(SHIPPED)
    env = PinPressionEnv(small_manifest, split="all")
    obs, info = env.reset(seed=0)
    env.close()
    pol.reset(0)
    pol.begin_episode(info)
    a = pol.act(obs)
    assert a.shape == (34,) and a.dtype == np.float32 and np.isfinite(a).all()
    assert np.array_equal(a, pol.act(obs))
    assert get_policy(str(SHIPPED)).name == "pin4x4-sac"
    # The first five objects in id order: the four primitives and the cube. Its episodes press
    # the pins for about 1,100 physics steps each, so the two random meshes are left out.
    ours, _ = evaluate(small_manifest, "all", get_policy(str(SHIPPED)), episodes=5, workers=1, progress=False)
    rand, _ = evaluate(small_manifest, "all", get_policy("random"), episodes=5, workers=1, progress=False)
    assert ours["overall"]["n"] == rand["overall"]["n"] == 5
    assert ours["overall"]["S"] > rand["overall"]["S"]
    held = {e["object_id"] for e in ours["episodes"] if e["success"]}
    assert {"primitives/box", "primitives/cylinder"} <= held


def test_a_file_is_not_a_policy(tmp_path: Path):
    from curate.errors import CurateError
    from curate.policies import get_policy

    f = tmp_path / "weights.safetensors"
    f.write_bytes(b"x")
    with pytest.raises(CurateError, match="is a folder"):
        get_policy(str(f))
    with pytest.raises(CurateError, match="not a policy folder"):
        get_policy(str(tmp_path))


def test_policies_readme_lists_every_folder():
    # The table in policies/README.md is how a newcomer finds the shipped folders.
    text = (REPO / "policies" / "README.md").read_text()
    folders = sorted(p.name for p in (REPO / "policies").iterdir() if p.is_dir())
    assert "pin4x4-sac-student" in folders and "pin4x4-embedded-demos-student" in folders
    assert [f for f in folders if f"| `{f}/" not in text] == []
