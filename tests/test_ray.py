"""The Ray backend (``--backend ray``) against the local process pool: the same manifest bytes,
the same eval table and logs, and a tiny training run on Ray rollout actors.

One local Ray instance (2 CPUs) serves the whole module: starting Ray takes several seconds.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
from conftest import write_primitives
from simkit import primitive_manifest

from curate.build.backends import Backend
from curate.cli import main
from curate.errors import CurateError

# Checked without importing ray: the xdist worker that runs no test of this file never loads it.
pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason="ray is not installed (the curate[ray] extra)")


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray instance with 2 CPUs, shared by every test here."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    # Workers at the test's niceness, not Ray's default +15 (starved on a busy machine).
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             _system_config={"worker_niceness": 0})
    yield
    ray.shutdown()


def _recipe_file(root: Path) -> Path:
    """Four primitives and two procedural shapes: convex, so the build takes seconds."""
    src = write_primitives(root / "src")
    p = root / "ray.toml"
    p.write_text(
        'name = "ray"\nseed = 5\n'
        f'[[sources]]\nkind = "folder"\npath = "{src}"\nunits = "m"\ndataset = "primitives"\n'
        f'[[sources]]\nkind = "procedural"\npath = "{root / "proc"}"\ncount = 2\n'
        "[split]\ntrain = 3\ntest = 3\n"
    )
    return p


def test_ray_build_equals_local_pool(ray_cluster, tmp_path: Path, capsys):
    recipe = _recipe_file(tmp_path)
    outs = {}
    for name in ("local", "ray"):
        out = tmp_path / name / "m.manifest.json"
        rc = main(["build", str(recipe), "--out", str(out), "--store", str(tmp_path / name / "store"),
                   "--workers", "2", "--no-progress", "--backend", name])
        assert rc == 0
        outs[name] = out
    printed = capsys.readouterr().out
    assert printed.count("6 built, 0 cached, 0 rejected") == 2
    assert outs["ray"].read_bytes() == outs["local"].read_bytes()
    doc = json.loads(outs["ray"].read_bytes())
    assert len(doc["objects"]) == 6 and not doc["rejected"]
    # Every object of the Ray build was committed to its own store by a Ray worker.
    assert len(list((tmp_path / "ray" / "store" / "objects").glob("*/*/result.json"))) == 6


def _die_on_box(task, recipe, store_root, tools):
    """A pipeline task whose worker process dies on the box (as a segfault would)."""
    import os

    from curate.build.tasks import run_task

    if task.record.id.endswith("/box"):
        os._exit(3)
    return run_task(task, recipe, store_root)


def test_ray_object_that_kills_its_worker_twice_is_rejected(ray_cluster, tmp_path: Path, monkeypatch):
    import sys

    import ray

    from curate.build import ray_backend
    from curate.build.recipe import build
    from curate.config import recipe_from_dict

    # Sent by value: Ray's workers cannot import this test module.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    monkeypatch.setattr(ray_backend, "_pipeline_task", _die_on_box)
    try:
        src = write_primitives(tmp_path / "src")
        recipe = recipe_from_dict({"name": "die", "sources": [{"kind": "folder", "path": str(src), "units": "m"}]})
        res = build(recipe, out=tmp_path / "m.manifest.json", store=tmp_path / "store", workers=2,
                    backend=Backend("ray"))
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert sorted(o["id"] for o in res.manifest["objects"]) == ["folder/coin", "folder/cylinder", "folder/wedge"]
    (rej,) = res.manifest["rejected"]
    assert rej["id"] == "folder/box" and rej["stage"] == "worker"
    assert rej["reason"].endswith("box.stl: the worker process died twice processing this object")


def test_ray_workers_enforce_the_memory_cap(ray_cluster, tmp_path: Path):
    """[limits] caps hold inside a Ray worker as in a local one (tests/test_caps.py)."""
    import trimesh

    from curate.build.recipe import build
    from curate.config import load_recipe

    src = tmp_path / "src"
    src.mkdir()
    trimesh.creation.box(extents=(0.04, 0.03, 0.05)).export(src / "box.stl")
    recipe = tmp_path / "caps.toml"
    # 2M oversampled surface points need ~1.5 GB: far over a 300 MiB allowance.
    recipe.write_text(f'name = "caps"\n[[sources]]\nkind = "folder"\npath = "{src}"\n'
                      "[limits]\nmax_memory_mb = 300\n[pointcloud]\nn_points = 2000000\n")
    res = build(load_recipe(recipe), out=tmp_path / "m.manifest.json", store=tmp_path / "store",
                workers=1, backend=Backend("ray"))
    assert res.manifest["objects"] == []
    (rej,) = res.manifest["rejected"]
    assert rej["stage"] == "write" and "out of memory (the cap is [limits] max_memory_mb = 300 MiB" in rej["reason"]


def test_ray_eval_table_and_logs_equal_local_pool(ray_cluster, tmp_path: Path, monkeypatch):
    manifest = primitive_manifest(tmp_path / "objects")
    # The logs name the git commit; one fixed for both runs, should a commit land in between.
    monkeypatch.setattr("curate.evaluation.eval.code_version", lambda: "0.1.0+gtest")
    tables = {}
    for name in ("local", "ray"):
        out = tmp_path / name / "table.json"
        rc = main(["eval", "--manifest", str(manifest), "--split", "all", "--policy", "random",
                   "--episodes", "4", "--seed", "3", "--workers", "2", "--backend", name,
                   "--log-dir", str(tmp_path / name / "logs"), "--out", str(out), "--no-progress"])
        assert rc == 0
        tables[name] = out
    assert tables["ray"].read_bytes() == tables["local"].read_bytes()
    assert json.loads(tables["ray"].read_bytes())["overall"]["n"] == 4
    logs = sorted(p.name for p in (tmp_path / "local" / "logs").glob("*.mcap"))
    assert len(logs) == 4 and logs == sorted(p.name for p in (tmp_path / "ray" / "logs").glob("*.mcap"))
    for n in logs:
        assert (tmp_path / "ray" / "logs" / n).read_bytes() == (tmp_path / "local" / "logs" / n).read_bytes()


def test_ray_train_rollout_actors(ray_cluster, tmp_path: Path):
    from curate.rl.sac import SACConfig
    from curate.rl.train import TrainConfig, Trainer

    manifest = primitive_manifest(tmp_path / "objects")
    # Stage 1 alone: the pre-collection and stage 2 run on the same actor pool, and the local
    # pool's tests (tests/test_rl.py) take the whole curriculum through it.
    # The first 2 x workers tasks go out before any update, at version 0, and an episode has
    # at most 11 steps: 48 steps outlast those 4 episodes, so a task sent after the first
    # update (learning_starts=1: right after the first result) is among the counted ones.
    cfg = TrainConfig(manifest=str(manifest), out=str(tmp_path / "run"), steps=48, workers=2, stage="1",
                      backend="ray", warm_start="none", val_split="", final_eval=False,
                      progress=False, learning_starts=1, utd=1.0, self_buffer=500, pre_buffer=8,
                      log_share=0.0, split="all", checkpoint_s=1e9, tensorboard=False)
    report = Trainer(cfg, SACConfig(batch_size=8, hidden=32)).run()
    p = report["progress"]
    assert sum(p["stage_steps"].values()) >= 12 and p["updates"] > 0
    rows = [json.loads(x) for x in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    # Both actors ran episodes, and picked up weights the learner published during the run.
    assert {r["worker"] for r in rows} == {0, 1}
    assert max(r["version"] for r in rows) >= 1
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["backend"] == "ray"


def test_backend_choice_is_checked():
    with pytest.raises(CurateError, match="unknown backend"):
        Backend("dask")
    with pytest.raises(CurateError, match="--backend ray"):
        Backend("local", "ray://head:10001")
    from curate.build.ray_backend import _check_reachable

    # A closed port fails at once with the address named (ray.init would retry for minutes).
    with pytest.raises(CurateError, match="127.0.0.1:1: no Ray head answers"):
        _check_reachable("127.0.0.1:1")


def test_worker_with_other_tool_versions_stops_the_build():
    from curate.build.ray_backend import check_tools
    from curate.build.store import tool_versions

    check_tools(tool_versions())
    with pytest.raises(CurateError, match=r"trimesh .* here, 0\.0 on the driver"):
        check_tools({**tool_versions(), "trimesh": "0.0"})


def test_more_actors_than_cpus_still_finish(ray_cluster, caplog):
    from curate.build.backends import map_unordered

    # 4 actors asked on 2 CPUs: an actor that can never start would hold its items forever.
    out = list(map_unordered(abs, [-1, -2, -3, -4, -5], 4, backend=Backend("ray")))
    assert sorted(out) == [1, 2, 3, 4, 5]
    assert "4 Ray actors asked for, but the cluster has 2 CPUs" in caplog.text
