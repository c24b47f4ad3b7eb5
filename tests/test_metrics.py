"""The paper's table from hand-made episode results."""

from __future__ import annotations

import orjson
import pytest

from curate.evaluation.metrics import (
    TABLE_KEYS,
    ci_width_line,
    episode_result,
    make_table,
    small_table_warning,
    summarize,
    to_markdown,
    to_text,
    write_table,
)


def res(ep, dataset, success, q1=0.0, tg=1.0, tl=2.0, mode="GtL"):
    info = {"object_id": f"{dataset}/o{ep}", "dataset": dataset, "success": success, "Q1": q1,
            "T_grasp": tg, "T_lift": tl, "mode": mode, "penetration_m": 0.001}
    return episode_result(info, episode=ep, seed=ep * 7, steps=3, episode_return=-30.0)


RESULTS = [
    res(0, "ycb", True, 0.2, 1.0, 2.0, "GwL"),
    res(1, "ycb", False, 0.9, 5.0, 5.0, "GtL"),
    res(2, "abc", True, 0.4, 0.5, 1.5, "GtL"),
    res(3, "abc", True, 0.6, 0.5, 2.5, "GwL"),
    res(4, "abc", False, 0.0, 2.75, 0.0, None),
]


def test_episode_result_record():
    r = RESULTS[0]
    assert r == {"episode": 0, "object_id": "ycb/o0", "dataset": "ycb", "seed": 0, "success": True,
                 "Q1": 0.2, "T_grasp": 1.0, "T_lift": 2.0, "mode": "GwL", "steps": 3,
                 "return": -30.0, "penetration_m": 0.001}
    # The dataset falls back to the id's prefix; an unknown mode becomes None.
    r2 = episode_result({"object_id": "kit/x", "mode": "weird"}, episode=1, seed=None, steps=1, episode_return=0)
    assert r2["dataset"] == "kit" and r2["mode"] is None and r2["success"] is False


def test_summary_values():
    s = summarize(RESULTS)
    assert tuple(s) == TABLE_KEYS
    assert s["n"] == 5
    assert s["S"] == pytest.approx(60.0)
    assert s["Q1"] == pytest.approx((0.2 + 0.4 + 0.6) / 3)  # over successes only
    assert s["T"] == pytest.approx((3.0 + 2.0 + 3.0) / 3)
    assert s["GwL"] == pytest.approx(40.0)
    assert s["GtL"] == pytest.approx(40.0)


def test_empty_and_no_success():
    assert summarize([]) == {"n": 0, "S": 0.0, "S_ci": None, "Q1": None, "T": None, "GwL": 0.0,
                             "GtL": 0.0}
    s = summarize([RESULTS[1]])
    assert s["S"] == 0.0 and s["Q1"] is None and s["T"] is None and s["GtL"] == 100.0
    assert s["S_ci"] == [0.0, pytest.approx(79.35, abs=0.01)]  # Wilson at 0/1


def test_table_shape_per_dataset_and_order_independence():
    t = make_table(RESULTS, policy="passive", manifest="m", split="test", seed=3)
    assert set(t) == {"overall", "per_dataset", "per_object", "episodes", "policy", "manifest",
                      "split", "seed"}
    assert list(t["per_dataset"]) == ["abc", "ycb"]
    assert t["per_dataset"]["ycb"]["S"] == pytest.approx(50.0)
    assert t["per_dataset"]["abc"]["n"] == 3
    for row in [t["overall"], *t["per_dataset"].values()]:
        assert tuple(row) == TABLE_KEYS
    t2 = make_table(list(reversed(RESULTS)), policy="passive", manifest="m", split="test", seed=3)
    assert orjson.dumps(t2) == orjson.dumps(t)


def test_text_markdown_and_files(tmp_path):
    t = make_table(RESULTS, policy="passive", manifest="m", split="tag:chal-h", seed=0)
    md = to_markdown(t)
    assert "| all | 5 | 60.0 | 23.1–88.2 | 0.400 | 2.67 | 40.0 | 40.0 |" in md
    assert "| abc | 3 |" in md and "| ycb | 2 |" in md
    assert "passive" in to_text(t)
    js, mdp, png = write_table(t, tmp_path / "out" / "table.json")
    assert orjson.loads(js.read_bytes()) == orjson.loads(orjson.dumps(t))
    assert mdp.read_text() == md
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Same table, same bytes (no timestamps in the PNG).
    _, _, png2 = write_table(t, tmp_path / "again" / "table.json")
    assert png2.read_bytes() == png.read_bytes()


def test_per_object_rates_and_episode_records():
    # Object ycb/o0 evaluated three times (two successes), abc/o2 once.
    rs = [res(0, "ycb", True), res(2, "abc", False)]
    rs += [{**res(k, "ycb", k != 3), "object_id": "ycb/o0"} for k in (1, 3)]
    t = make_table(rs, policy="p", manifest="m", split="all", seed=0)
    assert list(t["per_object"]) == ["abc/o2", "ycb/o0"]
    row = t["per_object"]["ycb/o0"]
    assert (row["n"], row["successes"]) == (3, 2)
    assert row["S"] == pytest.approx(200.0 / 3)
    lo, hi = row["S_ci"]
    assert lo < row["S"] < hi
    assert tuple(row) == ("n", "successes", "S", "S_ci")
    # The episode records travel in episode order, unchanged, for `curate compare`.
    assert [e["episode"] for e in t["episodes"]] == [0, 1, 2, 3]
    assert t["episodes"][2] == rs[1]
    # With an object repeated, the Markdown and the text gain a per-object section.
    md = to_markdown(t)
    assert "| ycb/o0 | 3 | 2 | 66.7 |" in md and "| object |" in md
    assert "ycb/o0" in to_text(t)
    single = make_table(RESULTS, policy="p", manifest="m", split="all", seed=0)
    assert "| object |" not in to_markdown(single)


def test_interval_width_line_and_small_table_warning():
    t = make_table(RESULTS, policy="passive", manifest="m", split="test", seed=0)
    assert ci_width_line(t) == "S 95% CI width: 65.2 points (23.1–88.2%, n = 5)"
    assert small_table_warning(t) == (
        "warning: only 5 episodes (a 95% Wilson interval of S 65.2 points wide); S is not "
        "comparable between policies below 30 episodes (--episodes, --episodes-per-object)")
    # 30 episodes or more: no warning, the width line still.
    big = make_table([res(k, "ycb", k % 2 == 0) for k in range(30)], policy="p", manifest="m",
                     split="test", seed=0)
    assert small_table_warning(big) is None
    assert ci_width_line(big) == "S 95% CI width: 33.7 points (33.2–66.8%, n = 30)"
    empty = make_table([], policy="p", manifest="m", split="test", seed=0)
    assert ci_width_line(empty) == "S 95% CI width: – (no episodes)"
    assert small_table_warning(empty).startswith("warning: only 0 episodes (no interval)")
