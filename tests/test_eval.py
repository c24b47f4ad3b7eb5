"""`curate eval` on a two-object manifest (a box and a cylinder), and `curate logs metrics`."""

from __future__ import annotations

import orjson
import pytest
from conftest import run_cli
from simkit import primitive_manifest

from curate.cli import main
from curate.errors import CurateError
from curate.evaluation.eval import evaluate, run_name
from curate.evaluation.metrics import small_table_warning, to_text
from curate.policies import REPO_POLICIES, get_policy


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    return primitive_manifest(tmp_path_factory.mktemp("eval_objects"))


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory, manifest):
    """`curate eval` with the passive baseline over both objects, logged."""
    root = tmp_path_factory.mktemp("eval_run")
    out = root / "table.json"
    run = run_cli(["eval", "--manifest", str(manifest), "--split", "all", "--policy", "passive",
                   "--seed", "2", "--log-dir", str(root / "logs"), "--out", str(out), "--no-progress"])
    assert run.returncode == 0, run.stderr
    return root, out, run


def test_eval_table_file_shape(cli_run):
    root, out, _ = cli_run
    table = orjson.loads(out.read_bytes())
    assert set(table) == {"overall", "per_dataset", "per_object", "episodes", "policy", "manifest",
                          "split", "seed"}
    assert table["policy"] == "passive" and table["split"] == "all" and table["seed"] == 2
    assert table["manifest"] == "simkit"
    assert set(table["overall"]) == {"n", "S", "S_ci", "Q1", "T", "GwL", "GtL"}
    assert table["overall"]["n"] == 2 and list(table["per_dataset"]) == ["simkit"]
    # The passive baseline holds a box and a cylinder (the env's physics sanity cases).
    assert table["overall"]["S"] == 100.0
    # Wilson at 2/2: the upper bound is exactly 100, the lower well below it.
    assert table["overall"]["S_ci"][1] == 100.0 and 30.0 < table["overall"]["S_ci"][0] < 40.0
    assert [e["object_id"] for e in table["episodes"]] == ["simkit/box", "simkit/cylinder"]
    assert [e["episode"] for e in table["episodes"]] == [0, 1]
    assert list(table["per_object"]) == ["simkit/box", "simkit/cylinder"]
    assert all(row["n"] == 1 and row["successes"] == 1 for row in table["per_object"].values())
    assert table["overall"]["Q1"] > 0 and table["overall"]["T"] > 0
    assert table["overall"]["GwL"] + table["overall"]["GtL"] == 100.0
    assert out.with_suffix(".md").read_text().startswith("**passive**")
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert len(list((root / "logs").glob("*.mcap"))) == 2


def test_small_table_warns_and_every_table_shows_its_interval_width(cli_run):
    _, out, run = cli_run
    table = orjson.loads(out.read_bytes())
    lo, hi = table["overall"]["S_ci"]
    # The table's lines are as before; the width line follows them, then the "wrote" line.
    lines = run.stdout.splitlines()
    assert lines[:-2] == to_text(table).splitlines()
    assert lines[-2] == f"S 95% CI width: {hi - lo:.1f} points ({lo:.1f}–{hi:.1f}%, n = 2)"
    assert lines[-1].startswith(f"wrote {out}")
    # Two episodes: a warning on stderr names the count and the interval's width.
    assert run.stderr.strip() == small_table_warning(table)
    assert "only 2 episodes" in run.stderr and f"{hi - lo:.1f} points wide" in run.stderr


def test_logs_metrics_equals_eval_table(cli_run, tmp_path):
    root, out, _ = cli_run
    again = tmp_path / "from_logs.json"
    assert main(["logs", "metrics", str(root / "logs"), "--out", str(again)]) == 0
    assert again.read_bytes() == out.read_bytes()


def test_workers_do_not_change_the_table(manifest, tmp_path):
    one, r1 = evaluate(manifest, "all", get_policy("random"), episodes=2, seed=9, workers=1, progress=False,
                       log_dir=tmp_path / "one")
    two, r2 = evaluate(manifest, "all", get_policy("random"), episodes=2, seed=9, workers=2, progress=False,
                       log_dir=tmp_path / "two")
    assert orjson.dumps(one) == orjson.dumps(two)
    assert r1 == r2
    # The logs are byte-identical too: sim-time stamps, no wall-clock, no host names.
    names = sorted(p.name for p in (tmp_path / "one").glob("*.mcap"))
    assert len(names) == 2 and names == sorted(p.name for p in (tmp_path / "two").glob("*.mcap"))
    for n in names:
        assert (tmp_path / "one" / n).read_bytes() == (tmp_path / "two" / n).read_bytes()


def test_split_selection_and_episode_cycling(manifest):
    table, results = evaluate(manifest, "test", get_policy("passive"), episodes=3, seed=0, progress=False)
    assert [r["object_id"] for r in results] == ["simkit/box"] * 3
    assert len({r["seed"] for r in results}) == 3
    t2, res2 = evaluate(manifest, "tag:chal-t", get_policy("passive"), episodes=1, seed=0, progress=False)
    assert [r["object_id"] for r in res2] == ["simkit/cylinder"]


def test_friction_sweep(manifest, tmp_path):
    out = tmp_path / "sweep.json"
    rc = main(["eval", "--manifest", str(manifest), "--split", "test", "--policy", "passive",
               "--sweep", "friction", "--sweep-values", "0", "0.2", "--no-log", "--out", str(out),
               "--no-progress"])
    assert rc == 0
    summary = orjson.loads((tmp_path / "sweep" / "sweep-friction.json").read_bytes())
    assert summary["field"] == "object_lateral_friction" and summary["values"] == [0.0, 0.2]
    s = [t["overall"]["S"] for t in summary["tables"]]
    # A box with vertical walls cannot be held without friction.
    assert s == [0.0, 100.0]
    assert (tmp_path / "sweep" / "sweep-friction.png").is_file()
    assert (tmp_path / "sweep" / "object_lateral_friction=0.0" / "table.json").is_file()


def test_sweep_logs_with_the_flags_of_a_single_eval(manifest, tmp_path):
    """--log-camera and --log-hz reach every value's logs, as they do without --sweep."""
    from curate.episodes.reader import read_episode

    out = tmp_path / "cam"
    rc = main(["eval", "--manifest", str(manifest), "--split", "test", "--policy", "passive",
               "--sweep", "friction", "--sweep-values", "0.2", "--episodes", "1", "--log-camera",
               "--log-hz", "0", "--out", str(out), "--no-progress"])
    assert rc == 0
    (log,) = sorted((out / "object_lateral_friction=0.2").glob("*.mcap"))
    ep = read_episode(log)
    assert ep.metadata["log_camera"] is True and ep.has_camera
    assert ep.metadata["log_rate"] == "control" and len(ep.camera) == len(ep.messages("/info"))

def test_bad_inputs(manifest, tmp_path):
    with pytest.raises(CurateError, match="unknown policy"):
        evaluate(manifest, "all", get_policy("no-such-policy"), progress=False)
    with pytest.raises(CurateError):
        evaluate(manifest, "tag:chal-h", get_policy("passive"), progress=False)
    with pytest.raises(CurateError, match="no such manifest"):
        evaluate(tmp_path / "missing.json", "all", get_policy("passive"), progress=False)
    with pytest.raises(CurateError, match="drives the 'wsg50'"):
        from curate.sim.env import EnvConfig

        evaluate(manifest, "all", get_policy("wsg50"), config=EnvConfig(gripper="pin"), progress=False)
    assert run_name("passive", "tag:chal-h", 3) == "passive-tag-chal-h-s3"
    assert run_name("passive", "test", 0, manifest="default") == "default-passive-test-s0"


def test_policy_paths_and_bare_folder_names(manifest, tmp_path, monkeypatch):
    shipped = REPO_POLICIES / "pin4x4-sac"
    monkeypatch.chdir(tmp_path)
    # A path with a "/" that leads nowhere says so, naming the path, not "unknown policy".
    r = run_cli(["eval", "--manifest", str(manifest), "--policy", "policies/nosuch", "--no-progress"])
    assert r.returncode != 0
    assert "policies/nosuch: no such policy folder" in r.stderr and "unknown policy" not in r.stderr
    # From another folder, the repository's folder of that path is offered.
    with pytest.raises(CurateError, match=f"did you mean {shipped}\\?"):
        get_policy("policies/pin4x4-sac")
    # A bare name finds the one folder it can mean, and loads it as that path.
    pol = get_policy("pin4x4-sac")
    assert pol.name == "pin4x4-sac" and pol.source == str(shipped) and pol.label == str(shipped)
    # Two different folders of that name: refused, both named.
    (tmp_path / "policies" / "pin4x4-sac").mkdir(parents=True)
    with pytest.raises(CurateError, match="ambiguous: did you mean policies/pin4x4-sac or "):
        get_policy("pin4x4-sac")
    # From the repository's root both paths are the same folder: it resolves, as typed there.
    monkeypatch.chdir(REPO_POLICIES.parent)
    assert get_policy("pin4x4-sac").label == "policies/pin4x4-sac"
    with pytest.raises(CurateError, match="unknown policy 'no-such-policy'"):
        get_policy("no-such-policy")
