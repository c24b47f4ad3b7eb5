"""The calibration readings (issue #28): the env settings they use, the baselines and patterns
they add, the per-dataset tags of paper_real, and bench/calibrate.py's bookkeeping."""

from __future__ import annotations

import copy
import dataclasses
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import simkit

from curate.errors import CurateError
from curate.evaluation.episode import run_episode
from curate.evaluation.scripted import PatternPolicy, random_patterns
from curate.policies import get_policy
from curate.sim.env import EnvConfig, PinPressionEnv, observation_size

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))

import calibrate  # noqa: E402


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("calibration")
    mp = simkit.cache_env(root / "cache")
    yield simkit.primitive_manifest(root / "objects")
    mp.__exit__(None, None, None)


def _episode(manifest, policy, **cfg):
    env = PinPressionEnv(manifest, split="test", config=EnvConfig(gripper=policy.gripper, **cfg))
    try:
        return run_episode(env, policy, env.object_ids[0], 3, 0, None, None)
    finally:
        env.close()


def test_random_gtl_holds_random_pins_then_lifts():
    pol = get_policy("random-gtl:2")
    assert pol.name == "random-gtl:2" and pol.gripper == "pin"
    obs = np.zeros(observation_size(4), np.float32)
    pol.reset(7)
    a0, a1 = pol.act(obs), pol.act(obs)
    assert np.array_equal(a0[:32], a1[:32]) and a0[:32].max() <= 0.055
    assert (a0[32], a0[33]) == (0.0, 0.0) and (a1[32], a1[33]) == (1.0, 1.0)
    pol.reset(7)
    assert np.array_equal(pol.act(obs), a0)
    with pytest.raises(CurateError, match="integer"):
        get_policy("random-gtl:x")
    with pytest.raises(CurateError, match="at least 1"):
        get_policy("random-gtl:0")


def test_random_patterns_are_seeded_and_keep_pins_off():
    a, b = random_patterns(4, seed=0), random_patterns(4, seed=0)
    assert a == b and a != random_patterns(4, seed=1)
    assert all(len(p.press_m) == 32 and p.ground_steps in (2, 3) for p in a)
    assert any(v < 0 for p in a for v in p.press_m)
    pol = PatternPolicy(a[0])
    act = pol.act(np.zeros(observation_size(4), np.float32))
    off = np.asarray(a[0].press_m) < 0
    assert np.all(act[:32][off] == 0.0) and act.shape == (34,)


def test_touching_rule_and_friction_anchor_run_and_differ_only_as_documented(manifest):
    base = _episode(manifest, get_policy("passive"))
    assert base["success"]
    touching = _episode(manifest, get_policy("passive"), success_rule="touching", lift_speed_mps=0.48,
                        hold_s=200 / 240)
    assert touching["success"] and touching["T_lift"] < base["T_lift"]
    anchored = _episode(manifest, get_policy("passive"), pin_friction_anchor=True)
    assert anchored["success"]
    # A 1 N flat jaw is under the Coulomb limit on a 50 g object: the touching rule cannot
    # rescue it, since the box falls out of the jaws during the lift.
    assert not _episode(manifest, get_policy("wsg50-f2f"), success_rule="touching", force_mode="total",
                        force_n=1.0)["success"]
    with pytest.raises(CurateError, match="success_rule"):
        EnvConfig(success_rule="height").validate()
    with pytest.raises(CurateError, match="ground_clearance_m"):
        EnvConfig(ground_clearance_m=-0.001).validate()


def test_ground_clearance_moves_the_gripper_start():
    low = EnvConfig(ground_clearance_m=0.001).gripper_spec()
    assert low.center_height_m == pytest.approx(EnvConfig().gripper_spec().center_height_m - 0.001)


def test_dataset_tags_tag_every_object_and_keep_the_split_stratified():
    from test_sets_split import pool, recipe

    from curate.sets import apply_sets

    objs = pool({"ycb": 50, "kit": 80})
    r = recipe(test_fraction=0.4, dataset_tags=True)
    r.challenge.chal_h = r.challenge.chal_t = 0
    plain = copy.deepcopy(objs)
    summary = apply_sets(objs, [], r, ".")
    assert all(o["tags"] == [o["source"]["dataset"]] for o in objs)
    assert summary["counts"]["tag"]["ycb"] == 50 and summary["counts"]["tag"]["kit"] == 80
    test = Counter(o["source"]["dataset"] for o in objs if o["split"] == "test")
    assert test == {"ycb": 20, "kit": 32}
    # The tags change no split: the same pool without them splits the same way.
    apply_sets(plain, [], dataclasses.replace(r, split=dataclasses.replace(r.split, dataset_tags=False)), ".")
    assert [o["split"] for o in plain] == [o["split"] for o in objs]


def test_readings_are_cited_and_rows_keep_their_definition():
    names = [r.name for r in calibrate.READINGS]
    assert len(names) == len(set(names)) and len(names) >= 7 and names[0] == "default"
    assert all(len(r.source) > 40 for r in calibrate.READINGS)
    by = {r.name: r for r in calibrate.READINGS}
    # wsg50-f2f is Fit2Form's own configuration: a friction reading leaves it as it is
    _, f2f = calibrate.row_setup(by["pybullet-mu-0.5"], "wsg50-f2f", 45.0)
    _, f2f0 = calibrate.row_setup(by["default"], "wsg50-f2f", 45.0)
    assert f2f == f2f0 and f2f.force_n == 1.0 and f2f.pin_rolling_friction == 1.0
    _, p = calibrate.row_setup(by["pybullet-mu-0.5"], "passive", 45.0)
    assert p.pin_lateral_friction == 0.5 and p.yaw_range_deg == 45.0
    pol, _ = calibrate.row_setup(by["random-gtl"], "random", 45.0)
    assert pol.name == "random-gtl:2"
    _, strong = calibrate.row_setup(by["f2f-class-force"], "wsg50-f2f", 45.0)
    assert strong.force_n == 3.0


def test_paper_rows_are_exact_fractions_of_the_tables_percentages():
    for ds, pct in (("ycb", {"passive": 60.76, "wsg50": 58.22, "random": 35.44, "policy": 81.01}),
                    ("kit", {"passive": 55.81, "wsg50": 41.09, "random": 24.03, "policy": 87.60})):
        for row, v in pct.items():
            k, n = calibrate.PAPER[ds][row]
            # within 0.01: the paper truncates 46/79 = 58.228% to 58.22
            assert abs(100 * k / n - v) < 0.01


def test_urdf_contact_erp_probe():
    # The probe's answer is a fact about the installed PyBullet; the reading f2f-contact-erp
    # rests on it, so it must be a plain boolean computed from real simulations.
    assert calibrate.urdf_contact_erp_ignored() is True


def test_summary_errors_and_passive_check():
    def table(successes):
        eps = [{"episode": i, "success": s} for i, s in enumerate(successes)]
        k = sum(successes)
        return {"episodes": eps, "overall": {"S": 100 * k / len(eps), "S_ci": [0, 100]}}

    cells = {}
    for reading, shift in (("default", 0), ("pybullet-mu-0.5", 40)):
        for ds, n in (("ycb", 79), ("kit", 129)):
            k = round(n * 0.6) - (shift * n // 100)
            cells[(reading, ds, "passive")] = table([i < k for i in range(n)])
            for row in ("wsg50", "wsg50-f2f", "random"):
                cells[(reading, ds, row)] = table([i < n // 2 for i in range(n)])
    by = {r.name: r for r in calibrate.READINGS}
    s = calibrate.summarise(cells, [by["default"], by["pybullet-mu-0.5"]], ["ycb", "kit"])
    assert s["default"]["passive_kept"] and not s["pybullet-mu-0.5"]["passive_kept"]
    assert s["pybullet-mu-0.5"]["cells"]["ycb/passive"]["vs_default"]["losses"] > 20
    assert s["default"]["sse_wsg50"] > 0 and "fits_wsg50" in s["default"]
    md = calibrate.to_markdown(s, ["ycb", "kit"])
    assert "**paper**" in md and "| pybullet-mu-0.5 |" in md


def test_paper_real_recipe_matches_paper_embedded_and_finds_every_object():
    """A dry run of manifests/paper_real.toml: normalised as paper_embedded, split 60 / 40 with
    dataset tags, and every file of ../shared/real read (75 YCB, 123 KIT)."""
    from curate.build.recipe import collect_records
    from curate.config import load_recipe

    real = load_recipe(ROOT / "manifests" / "paper_real.toml")
    emb = load_recipe(ROOT / "manifests" / "paper_embedded.toml")
    for section in ("normalize", "repair", "decompose", "pointcloud", "verify"):
        assert getattr(real, section) == getattr(emb, section), section
    assert real.split.test_fraction == 0.4 and real.split.dataset_tags
    assert (real.challenge.chal_h, real.challenge.chal_t) == (0, 0)
    if not (ROOT.parent / "shared" / "real" / "ycb").is_dir():
        pytest.skip("../shared/real is not on this machine")
    records, rejected, warnings = collect_records(real)
    assert not rejected and not warnings
    assert Counter(r.id.split("/", 1)[0] for r in records) == {"ycb": 75, "kit": 123}
