"""``curate expert`` (issue #29): the candidate library, the table, resuming, the summary."""

from __future__ import annotations

import json

import numpy as np
import pytest
import simkit

from curate.cli import main
from curate.errors import CurateError
from curate.evaluation.scripted import LIBRARY, STRATEGIES, ScriptedPolicy
from curate.policies import get_policy
from curate.rl.expert.candidates import SearchSpec, expand, family, search_patterns
from curate.rl.expert.table import Table, unit_seed, unit_yaw
from curate.sim.env import observation_size


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert")
    mp = simkit.cache_env(root / "cache")
    yield simkit.primitive_manifest(root / "objects")
    mp.__exit__(None, None, None)


def test_library_families_and_names():
    assert len(LIBRARY) + 1 >= 48  # with passive
    assert all(LIBRARY[n] == s for n, s in STRATEGIES.items())
    subsets = {s.rows for s in LIBRARY.values() if s.press_m is None and s.ground_steps == 2
               and s.air_steps == 0 and s.finger_rows is None}
    assert len(subsets) == 15  # every non-empty subset of the 4 rows (None = all four)
    assert {s.press_m for s in LIBRARY.values()} >= {None, 0.005, 0.01, 0.025, 0.04}
    assert {s.ground_steps for s in LIBRARY.values()} == {1, 2, 3}
    assert {s.air_steps for s in LIBRARY.values()} >= {0, 1, 2, 3, 4}
    for name in ("a0-bfull-2", "all-1-air2", "rows-13-2"):
        assert get_policy(f"scripted:{name}").name == f"scripted:{name}"


def test_unequal_fingers_extend_only_their_rows():
    pol = ScriptedPolicy("a0-bfull-2")
    act = pol.act(np.zeros(observation_size(4), np.float32))
    a, b = act[:16], act[16:32]
    assert np.all(a[:4] == 0.055) and np.all(a[4:] == 0.0)  # finger +1: bottom row only
    assert np.all(b == 0.055)  # finger -1: its whole face


def test_candidate_specs():
    names, search = expand(["library", "search:16"])
    assert names[0] == "passive" and len(names) == len(LIBRARY) + 1 and search == SearchSpec(16)
    assert expand(["passive", "scripted", "passive"])[0][:2] == ["passive", "scripted:all-1"]
    assert family("scripted:bottom1-1-air2") == "grasp-while-lift" and family("pattern:search-001") == "search"
    for bad, match in (("search:x", "integer"), ("scripted:nope", "unknown scripted"), ("wsg50", "pin grasps"),
                       ("nothing", "unknown candidate")):
        with pytest.raises(CurateError, match=match):
            expand([bad])


def test_search_stops_at_the_first_success_and_is_seeded():
    calls = []

    def evaluate(press, steps):
        calls.append(press.copy())
        ok = len(calls) == 7
        return ok, float(ok) * 10 + float((press >= 0).mean())

    runs = list(search_patterns(np.random.default_rng(3), SearchSpec(16), evaluate))
    assert len(runs) == 7 and runs[-1][2] and all(len(p) == 32 for p, *_ in runs)
    again = []
    list(search_patterns(np.random.default_rng(3), SearchSpec(16), lambda p, s: (again.append(p) or False, 0.0)))
    assert len(again) == 16 and all(np.array_equal(x, y) for x, y in zip(calls[:6], again[:6]))


def test_units_are_seeded():
    assert unit_yaw(0, "a/b", 0, 45) == 0.0
    y = unit_yaw(0, "a/b", 1, 45)
    assert -45 <= y <= 45 and y == unit_yaw(0, "a/b", 1, 45) != unit_yaw(1, "a/b", 1, 45)
    assert unit_seed(0, "a/b", 1) != unit_seed(0, "a/b", 2)


def test_table_survives_a_cut_journal(tmp_path):
    t = Table(tmp_path, shard_rows=2)
    row = {"object": "o", "yaw_index": 0, "candidate": "passive", "success": True}
    t.add([dict(row)])
    with open(t.journal, "a") as fh:
        fh.write('{"object": "o", "yaw_ind')  # a kill in the middle of a line
    assert [r["candidate"] for r in Table(tmp_path, 2).load()] == ["passive"]


def test_expert_table_resume_and_summary(manifest, tmp_path, capsys):
    out = tmp_path / "table"
    args = ["expert", "--manifest", str(manifest), "--split", "all", "--yaws", "2", "--keep", "1",
            "--out", str(out), "--candidates", "passive", "scripted:all-2", "scripted:bottom1-1-air2",
            "search:2", "--workers", "1", "--shard-rows", "4", "--no-progress"]
    assert main(args) == 0
    import pyarrow.parquet as pq

    rows = [r for p in sorted((out / "shards").glob("*.parquet")) for r in pq.read_table(p).to_pylist()]
    # unit 0: all three candidates on both objects; unit 1: each object's best one
    assert len([r for r in rows if r["yaw_index"] == 0 and not r["candidate"].startswith("pattern:")]) == 6
    assert len([r for r in rows if r["yaw_index"] == 1 and not r["candidate"].startswith("pattern:")]) == 2
    assert {"object", "yaw_deg", "seed", "candidate", "success", "Q1", "T", "steps", "mode",
            "early_exit", "press"} <= set(rows[0])
    assert all(r["yaw_deg"] == 0.0 for r in rows if r["yaw_index"] == 0)
    for r in rows:
        if r["candidate"].startswith("pattern:"):
            assert len(r["press"]) == 32 and r["ground_steps"] in (2, 3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == len(rows) and summary["coverage"]["objects"] == 2
    assert summary["all"]["oracle_S"] >= summary["all"]["passive_S"]
    assert (out / "summary.png").is_file() and "oracle S" in (out / "summary.md").read_text()
    # A second run without --resume refuses; with it, nothing is left to do.
    with pytest.raises(CurateError, match="--resume"):
        from curate.rl.expert.table import ExpertConfig, run_expert

        run_expert(ExpertConfig(manifest=str(manifest), split="all", out=str(out)), progress=False)
    assert main(args + ["--resume"]) == 0
    meta = json.loads((out / "expert.json").read_text())
    assert len(meta["stretches"]) == 2 and meta["stretches"][1]["episodes"] == 0
    # A resume may change the candidates (each stretch records its own), not the episodes.
    extra = args[:args.index("--candidates") + 1] + ["scripted:bottom1-2"] + args[args.index("--workers"):]
    assert main([*extra, "--keep", "0", "--resume"]) == 0
    meta = json.loads((out / "expert.json").read_text())
    assert meta["stretches"][2]["candidates"] == ["scripted:bottom1-2"] and meta["stretches"][2]["episodes"] == 4
    assert "stretch 3: scripted:bottom1-2, keep 0" in (out / "summary.md").read_text()
    with pytest.raises(CurateError, match="yaws=2"):
        run_expert(ExpertConfig(manifest=str(manifest), split="all", yaws=3, out=str(out), resume=True),
                   progress=False)


def test_summary_rates_are_percent():
    from curate.rl.expert.summary import summarise

    rows = [{"object": f"o{i}", "yaw_index": 0, "dataset": "d", "candidate": c, "family": "x",
             "success": ok, "Q1": 0.1, "T": 1.0}
            for i in range(4) for c, ok in (("passive", i < 2), ("scripted:all-2", i < 3))]
    s = summarise(rows, {"stretches": [{"wall_s": 60.0, "workers": 2}]})
    assert s["all"]["passive_S"] == 50.0 and s["all"]["oracle_S"] == 75.0
    lo, hi = s["all"]["passive_ci"]
    assert 10 < lo < 50 < hi < 95
    assert s["coverage"] == {"objects": 4, "held_at_every_yaw": 3, "held_at_some_yaw": 0, "held_at_none": 1}
    assert s["episodes_per_core_minute"] == 4.0


def test_docs_list_every_strategy():
    from pathlib import Path

    text = (Path(__file__).resolve().parent.parent / "docs" / "expert.md").read_text()
    missing = [n for n in LIBRARY if f"`{n}`" not in text]
    assert not missing, f"docs/expert.md does not list {missing}"


def test_sigterm_stops_a_stretch_with_its_record(manifest, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    out = tmp_path / "t"
    repo = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(repo)}
    proc = subprocess.Popen([sys.executable, "-c", "from curate.cli import main; raise SystemExit(main())", "expert",
                             "--manifest", str(manifest), "--split", "all", "--yaws", "3", "--out", str(out),
                             "--candidates", "library", "--workers", "1", "--no-progress"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    journal = out / "journal.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (journal.is_file() and journal.read_text().count("\n") >= 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    meta = json.loads((out / "expert.json").read_text())
    assert meta["stretches"][0]["episodes"] >= 2
    assert (out / "summary.md").is_file()


@pytest.fixture(scope="module")
def tables(manifest, tmp_path_factory):
    """A fit table (train, 2 yaws) and a validation table (test, 1 yaw), 3 candidates each."""
    root = tmp_path_factory.mktemp("tables")
    cands = ["--candidates", "passive", "scripted:all-2", "scripted:bottom1-1-air2", "--workers", "1", "--no-progress"]
    assert main(["expert", "--manifest", str(manifest), "--split", "train", "--yaws", "2",
                 "--out", str(root / "fit"), *cands]) == 0
    assert main(["expert", "--manifest", str(manifest), "--split", "test", "--yaws", "1",
                 "--out", str(root / "val"), *cands]) == 0
    return root


def test_chooser_fits_cross_validates_loads_and_validates_paired(manifest, tables, tmp_path):
    from curate.rl.expert.chooser import ChooserPolicy, choose

    out = tmp_path / "pol"
    base = ["train-chooser", "--table", str(tables / "fit"), "--val-table", str(tables / "val"),
            "--epochs", "30", "--margins", "0", "1", "--workers", "1", "--out", str(out)]
    # The validation objects may not be fitted on.
    with pytest.raises(CurateError, match="share 1 objects"):
        from curate.cliutil import dataclass_from_args  # noqa: F401
        from curate.rl.expert.chooser import ChooserConfig, train_chooser

        train_chooser(ChooserConfig(table=[str(tables / "fit")], fit_split="all", val_table=str(tables / "val"),
                                    out=str(out), workers=1))
    assert main([*base, "--fit-split", "train"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["kind"] == "chooser" and cfg["candidates"][0] == "passive" and len(cfg["candidates"]) == 3
    cv = cfg["fit"]["cross_validation"]
    assert cv["by_margin"] is None and cv["margin"] == 1.0  # one train object: nothing to hold out
    pol = get_policy(str(out))
    assert isinstance(pol, ChooserPolicy) and pol.label == str(out)
    v = json.loads((out / "validation.json").read_text())
    assert v["units"] == 1 and v["objects"] == 1 and set(v["choices"]) <= set(cfg["candidates"])
    u = v["per_unit"][0]
    assert v["wins"] == int(u["success"] and not u["passive"]) and v["losses"] == int(u["passive"] and not u["success"])
    assert v["oracle"]["S"] >= max(v["passive"]["S"], 0.0)
    # the rule: the best only when it beats passive by more than the margin
    p = np.array([[0.5, 0.7, 0.6], [0.5, 0.55, 0.2]])
    assert choose(p, 0.1).tolist() == [1, 0] and choose(p, 0.0).tolist() == [1, 1]


def test_expert_validate_pairs_a_policy_with_the_tables_passive(tables, tmp_path, capsys):
    out = tmp_path / "v.json"
    assert main(["expert-validate", "--policy", "passive", "--table", str(tables / "val"), "--workers", "1",
                 "--out", str(out)]) == 0
    v = json.loads(out.read_text())
    # passive replayed on the table's own passive episode holds exactly where it held there
    assert v["units"] == 1 and (v["wins"], v["losses"]) == (0, 0) and v["policy"] == v["passive"]
    assert v["per_unit"][0]["success"] == v["per_unit"][0]["passive"]
    assert "passive: 1 episodes on 1 objects" in capsys.readouterr().out
    assert main(["expert-validate", "--policy", "passive", "--table", str(tmp_path), "--workers", "1"]) == 2
    assert main(["expert-validate", "--policy", "wsg50", "--table", str(tables / "val"), "--workers", "1"]) == 2
    assert "pin-gripper episodes" in capsys.readouterr().err


def test_sac_from_the_expert_clones_the_held_units_and_keeps_them_apart(manifest, tables, tmp_path):
    """--warm-start expert: each held train unit's most reliable held candidate is replayed and
    cloned, passive beside it where passive lost; with --demo-share they sit in a buffer of their
    own that gives that share of every batch, and a resume refills it from the cache."""
    from curate.rl.config import SACConfig
    from curate.rl.train import TrainConfig, Trainer

    rows = Table(tables / "fit", 256).load()
    held_units = {(r["object"], r["yaw_index"]) for r in rows if r["success"]}
    lost_by_passive = {(r["object"], r["yaw_index"]) for r in rows if r["candidate"] == "passive" and not r["success"]}
    cfg = TrainConfig(manifest=str(manifest), out=str(tmp_path / "run"), split="train", stage="2",
                      ablation="no_curriculum_no_pre", steps=4, workers=0, warm_start="expert",
                      expert_table=str(tables / "fit"), demo_share=0.5, bc_updates=3, critic_warmup_updates=2,
                      learning_starts=1, val_split="", final_eval=False, tensorboard=False, progress=False,
                      log_share=0.0)
    sac = SACConfig(critic_layernorm=True, batch_size=8, hidden=32)
    tr = Trainer(cfg, sac)
    tr.run()
    ws = json.loads((tmp_path / "run" / "warm_start.json").read_text())
    assert ws["source"] == "expert" and ws["cloned_episodes"] == len(held_units)
    assert ws["episodes"] == len(held_units) + len(held_units & lost_by_passive)
    assert ws["success"] == pytest.approx(len(held_units) / ws["episodes"])  # the replays hold as the table did
    assert (tmp_path / "run" / "warm_start.safetensors").is_file()
    assert any(isinstance(m, __import__("torch").nn.LayerNorm) for m in tr.sac.q1.body.modules())
    assert tr.sampler.buffers[-1] is tr.demo_buf and tr.sampler.shares[-1] == 0.5
    n_demo = len(tr.demo_buf)
    episodes = (tmp_path / "run" / "episodes.jsonl").read_text().count('"demo": true')
    with pytest.raises(CurateError, match="expert-table"):
        Trainer(TrainConfig(manifest=str(manifest), out=str(tmp_path / "x"), warm_start="expert"), sac)
    again = Trainer(TrainConfig(**{**cfg.__dict__, "steps": 40, "resume": True}), sac)
    again.run()
    assert len(again.demo_buf) == n_demo  # from the cache: no demonstration ran again
    assert (tmp_path / "run" / "episodes.jsonl").read_text().count('"demo": true') == episodes


def test_cross_validation_finds_a_learnable_choice_and_margin_one_is_passive():
    from curate.rl.expert.chooser import ChooserConfig, Units, cross_validate

    rng = np.random.default_rng(0)
    n = 120
    x = rng.normal(size=(n, 6)).astype(np.float32)
    # passive holds the objects with x0 < 0, candidate 1 those with x0 > 0, candidate 2 none
    y = np.stack([x[:, 0] < 0, x[:, 0] > 0, np.zeros(n, bool)], 1).astype(np.float32)
    u = Units([(f"o{i // 2:03d}", i % 2) for i in range(n)], x, y, np.ones_like(y, dtype=bool))
    cv = cross_validate(u, ChooserConfig(epochs=150, margins=[0.0, 0.2, 1.0]))
    assert cv["passive_S"] == round(100 * float(y[:, 0].mean()), 1) and cv["oracle_S"] == 100.0 and cv["objects"] == 60
    assert cv["by_margin"]["1.0"] == cv["passive_S"]  # margin 1 can never be beaten
    assert cv["by_margin"]["0.0"] >= 90.0 and cv["margin"] < 1.0


def test_two_tables_with_the_same_unit_numbers_stay_apart(tmp_path):
    """Unit 0 of a table made with --seed 1 is another episode than unit 0 of a --seed 0 one:
    the chooser keeps both, each with its own labels and first observation."""
    from curate.rl.expert.chooser import load_units

    for i, held in enumerate((True, False)):
        t = tmp_path / f"t{i}"
        t.mkdir()
        (t / "expert.json").write_text(json.dumps({"settings": {"manifest": "m", "split": "train"}}))
        Table(t, 256).add([{"object": "o", "yaw_index": 0, "yaw_deg": 10.0 * i, "seed": i, "candidate": c,
                            "success": held if c == "passive" else not held, "Q1": 0.1, "T": 1.0}
                           for c in ("passive", "scripted:all-2")])
        np.savez(t / "first_features.npz", object=np.array(["o"]), yaw_index=np.array([0]), x=np.full((1, 3), i, np.float32))
    u, cands, _ = load_units([tmp_path / "t0", tmp_path / "t1"], None, None, workers=1)
    assert cands == ["passive", "scripted:all-2"] and len(u.keys) == 2
    assert u.y.tolist() == [[1.0, 0.0], [0.0, 1.0]] and u.x[:, 0].tolist() == [0.0, 1.0]
