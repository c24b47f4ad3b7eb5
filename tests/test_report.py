"""The policy report's extra tables: Chal-H by height band, the training budget by stretch, and
stored baseline tables reused only with the same settings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from curate.rl.report import _stored_baseline, height_bands, lowest_tip_centre_m, stretch_table


def _table(path: Path, results: list[tuple[str, bool]], **extra) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    eps = [{"episode": i, "object_id": oid, "seed": i, "success": ok} for i, (oid, ok) in enumerate(results)]
    path.write_text(json.dumps({"episodes": eps, **extra}))
    return path


def test_lowest_tip_centre_is_the_bottom_row():
    # ground clearance + tip radius: the bottom row's sphere centres, 9 mm for the default grid.
    assert lowest_tip_centre_m() == pytest.approx(0.009)


def test_height_bands_split_by_resting_height(tmp_path: Path):
    manifest = tmp_path / "m.manifest.json"
    manifest.write_text(json.dumps({
        "schema_version": 1, "name": "m", "recipe_sha256": "", "seed": 0, "tool_versions": {}, "rejected": [],
        "objects": [{"id": "flat", "extents_m": [0.055, 0.04, 0.005]},
                    {"id": "tall", "extents_m": [0.055, 0.04, 0.012]}]}))
    a = _table(tmp_path / "a.json", [("flat", False), ("tall", True), ("flat", False), ("tall", False)])
    b = _table(tmp_path / "b.json", [("flat", True), ("tall", True), ("flat", False), ("tall", True)])
    hb = height_bands(manifest, {"a": a, "b": b})
    assert hb["below"]["a"] == {"n": 2, "objects": 1, "S": 0.0}
    assert hb["above"]["a"]["S"] == 50.0
    assert hb["below"]["b"]["S"] == 50.0 and hb["above"]["b"]["S"] == 100.0


def test_stretch_table_adds_up_the_stretches():
    prog = {"stretches": [
        {"began": "2026-12-19T21:41:00+00:00", "from": "start", "lost": [], "transitions": 1000,
         "updates": 900, "episodes": 200, "wall_s": 3600.0},
        {"began": "2026-12-20T09:00:00+00:00", "from": "committed", "lost": ["the buffers"],
         "transitions": 500, "updates": 500, "episodes": 100, "wall_s": 1800.0}]}
    text = stretch_table(prog)
    assert "| total | | | 1,500 | 1,400 | 300 | 1.50 h |" in text
    assert "the buffers" in text and "nothing" in text


def test_stored_baselines_are_reused_only_with_the_same_settings(tmp_path: Path):
    settings = {"episodes_per_object": 3, "yaw_range_deg": 45.0, "seed": 0}
    _table(tmp_path / "passive" / "tag-chal-t.json", [("x", True)], bench_settings=settings)
    assert _stored_baseline(tmp_path, "passive", "tag:chal-t", 3, 45.0, 0) is not None
    assert _stored_baseline(tmp_path, "passive", "tag:chal-t", 1, 45.0, 0) is None
    assert _stored_baseline(tmp_path, "passive", "test", 3, 45.0, 0) is None
    assert _stored_baseline(None, "passive", "tag:chal-t", 3, 45.0, 0) is None
