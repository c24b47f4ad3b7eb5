"""`curate compare` on real eval runs of the small manifest, and `--episodes-per-object`."""

from __future__ import annotations

import orjson
import pytest

from curate.cli import main
from curate.errors import CurateError
from curate.evaluation.compare import BLOCK_KEYS, compare_tables, manifest_tags
from curate.evaluation.eval import episode_seed, evaluate
from curate.evaluation.metrics import write_table
from curate.evaluation.stats import mcnemar_exact
from curate.policies import get_policy

# "all" holds tagged objects (the coin is chal-h, the wedge chal-t), so per-tag rows exist.
SPLIT = "all"


@pytest.fixture(scope="module")
def runs(small_manifest, tmp_path_factory):
    """wsg50 and random on every object, two episodes per object, same seed; tables on disk.
    (Two of the cheapest policies to run: the passive pins press until they settle, which took
    about twice the WSG50's time here, 8.4 s against 4.4 s for the seven objects.)"""
    root = tmp_path_factory.mktemp("compare")
    out = {}
    for policy in ("wsg50", "random"):
        table, results = evaluate(small_manifest, SPLIT, get_policy(policy), seed=4, episodes_per_object=2,
                                  log_dir=None, progress=False)
        path = root / f"{policy}.json"
        write_table(table, path)
        out[policy] = (path, table, results)
    return out


def test_episodes_per_object_doubles_the_episodes(runs, small_manifest):
    _, table, results = runs["wsg50"]
    ids = sorted(table["per_object"])
    assert ids == sorted(manifest_tags(small_manifest))
    n = 2 * len(ids)
    assert len(results) == n == table["overall"]["n"]
    assert [r["object_id"] for r in results] == ids + ids
    # Every episode has its own seed, derived from its index as with --episodes.
    assert [r["seed"] for r in results] == [episode_seed(4, k) for k in range(n)]
    assert len({r["seed"] for r in results}) == n
    for oid, row in table["per_object"].items():
        ok = sum(r["success"] for r in results if r["object_id"] == oid)
        assert (row["n"], row["successes"]) == (2, ok)
        assert row["S_ci"][0] <= row["S"] <= row["S_ci"][1]
    assert table["episodes"] == results
    with pytest.raises(CurateError, match="not both"):
        evaluate(small_manifest, SPLIT, get_policy("passive"), episodes=3, episodes_per_object=2, progress=False)
    with pytest.raises(CurateError, match="at least 1"):
        evaluate(small_manifest, SPLIT, get_policy("passive"), episodes_per_object=0, progress=False)


def test_compare_counts_match_the_episode_lists(runs, small_manifest, tmp_path, capsys):
    (pa, ta, ra), (pb, tb, rb) = runs["wsg50"], runs["random"]
    result = compare_tables(pa, pb, manifest_tags(small_manifest))
    ov = result["overall"]
    assert tuple(ov) == BLOCK_KEYS
    by_key = {(r["object_id"], r["seed"]): r["success"] for r in rb}
    wins = sum(r["success"] and not by_key[(r["object_id"], r["seed"])] for r in ra)
    losses = sum(by_key[(r["object_id"], r["seed"])] and not r["success"] for r in ra)
    assert (ov["wins"], ov["losses"], ov["ties"]) == (wins, losses, len(ra) - wins - losses)
    assert ov["n"] == len(ra)
    assert ov["S_A"] == ta["overall"]["S"] and ov["S_B"] == tb["overall"]["S"]
    assert ov["diff"] == pytest.approx(ov["S_A"] - ov["S_B"])
    assert -100.0 <= ov["diff_ci"][0] <= ov["diff"] <= ov["diff_ci"][1] <= 100.0
    assert ov["p_mcnemar"] == mcnemar_exact(wins, losses)
    # Per dataset: the groups partition the episodes.
    assert list(result["per_dataset"]) == sorted(ta["per_dataset"])
    assert sum(b["n"] for b in result["per_dataset"].values()) == len(ra)
    assert sum(b["wins"] for b in result["per_dataset"].values()) == wins
    # Per tag: each tag's block counts the episodes of the objects the manifest tags with it.
    tags = manifest_tags(small_manifest)
    assert list(result["per_tag"]) == sorted({t for ts in tags.values() for t in ts})
    assert result["per_tag"]
    for tag, blk in result["per_tag"].items():
        assert blk["n"] == sum(tag in tags[r["object_id"]] for r in ra)

    out = tmp_path / "cmp.json"
    capsys.readouterr()
    assert main(["compare", str(pa), str(pb), "--manifest", str(small_manifest), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "McNemar p" in text and text.splitlines()[3].startswith("all")
    written = orjson.loads(out.read_bytes())
    assert written == orjson.loads(orjson.dumps(result))
    assert written["a"]["policy"] == "wsg50" and written["b"]["policy"] == "random"
    # Swapping A and B swaps wins and losses and negates the difference.
    swapped = compare_tables(pb, pa)
    assert (swapped["overall"]["wins"], swapped["overall"]["losses"]) == (losses, wins)
    assert swapped["overall"]["diff"] == pytest.approx(-ov["diff"])
    assert "per_tag" not in swapped


def test_compare_refuses_other_seeds(runs, small_manifest, tmp_path, capsys):
    pa = runs["wsg50"][0]
    # Two episodes are enough: under another seed no (object, seed) pair can match.
    table, _ = evaluate(small_manifest, SPLIT, get_policy("wsg50"), seed=5, episodes=2,
                        log_dir=None, progress=False)
    other = tmp_path / "seed5.json"
    write_table(table, other)
    with pytest.raises(CurateError, match="do not evaluate the same objects and seeds") as e:
        compare_tables(pa, other)
    assert str(pa) in str(e.value) and str(other) in str(e.value)
    assert main(["compare", str(pa), str(other)]) == 2
    assert "same objects and seeds" in capsys.readouterr().err


def test_compare_refuses_a_table_without_episodes(runs, tmp_path):
    pa = runs["wsg50"][0]
    old = orjson.loads(pa.read_bytes())
    del old["episodes"]
    p = tmp_path / "old.json"
    p.write_bytes(orjson.dumps(old))
    with pytest.raises(CurateError, match="no per-episode records"):
        compare_tables(pa, p)
