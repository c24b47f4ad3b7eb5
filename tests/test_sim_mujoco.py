"""The second engine: MJCF export of objects and grippers, and the bench on MuJoCo."""

from __future__ import annotations

import json
import warnings

import gymnasium
import numpy as np
import pytest
import simkit

import curate  # noqa: F401  (registers curate/PinPression-v0)
from curate.policies import get_policy
from curate.sim.env import EnvConfig, PinPressionEnv, observation_size

mujoco = pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("simkit_mujoco")
    mp = simkit.cache_env(root / "cache")
    yield simkit.primitive_manifest(root / "objects")
    mp.__exit__(None, None, None)


def _full_inertia(m, body: int) -> np.ndarray:
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, m.body_iquat[body])
    r = r.reshape(3, 3)
    return r @ np.diag(m.body_inertia[body]) @ r.T


def _check_export(manifest, tmp_path, at_least: int) -> None:
    """Export every object of ``manifest`` and check each loads with its mass, COM, inertia,
    hulls and friction, and that ``objects.xml`` holds them all."""
    from curate.cli import main

    out = tmp_path / "mjcf"
    assert main(["export", "mjcf", str(manifest), "--out", str(out)]) == 0
    index = json.loads((out / "index.json").read_text())
    entries = {o["id"]: o for o in json.loads(manifest.read_text())["objects"]}
    assert len(index["objects"]) == len(entries) >= at_least
    for o in index["objects"]:
        e = entries[o["id"]]
        m = mujoco.MjModel.from_xml_path(str(out / o["file"]))
        b = m.body(o["name"]).id
        assert m.body_mass[b] == pytest.approx(e["mass_kg"], rel=1e-9)
        assert np.allclose(m.body_ipos[b], e["com"], atol=1e-9)
        inertia = np.asarray(e["inertia"])
        assert np.allclose(_full_inertia(m, b), inertia, rtol=1e-6, atol=1e-6 * np.abs(inertia).max())
        hulls = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b and m.geom_contype[g]]
        assert len(hulls) == len(e["collision"]) == o["hulls"]
        assert np.allclose(m.geom_friction[hulls[0]], [0.2, 0.0, 0.001])
    every = mujoco.MjModel.from_xml_path(str(out / "objects.xml"))
    assert every.nbody == len(entries) + 1
    _check_scene(out, index, entries)


def _check_scene(out, index: dict, entries: dict) -> None:
    """``scene.xml`` stands up: with the bench's settings, over 1 s of simulated time every
    object stays within 1 mm of its resting height (and in xy), touching nothing but the
    floor, and the pin gripper beside them holds still."""
    m = mujoco.MjModel.from_xml_path(str(out / index["scene"]))
    assert m.opt.timestep == pytest.approx(1 / 480) and m.opt.impratio == 10
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert m.nu == 33 and m.nlight == 2  # the 4x4 pin gripper's 32 pins and its lift
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    names = [o["name"] for o in index["objects"]]
    start = {n: d.body(n).xpos.copy() for n in names}
    for o in index["objects"]:
        assert start[o["name"]][2] == pytest.approx(entries[o["id"]]["resting_pose"]["position"][2], abs=1e-12)
    for _ in range(round(1.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
    assert d.time == pytest.approx(1.0)
    for n in names:
        moved = d.body(n).xpos - start[n]
        assert abs(moved[2]) < 0.001 and np.hypot(*moved[:2]) < 0.001, (n, moved)
    floor = m.geom("floor").id
    assert d.ncon > 0 and all(floor in c.geom for c in d.contact[:d.ncon])
    assert abs(d.joint("lift").qpos[0]) < 1e-6
    assert np.abs([d.joint(f"pin_{i}").qpos[0] for i in range(32)]).max() < 1e-6


def test_scene_stands_and_each_object_file_includes_into_a_scene(manifest, tmp_path):
    from curate.cli import main

    out = tmp_path / "mjcf"
    assert main(["export", "mjcf", str(manifest), "--out", str(out)]) == 0
    index = json.loads((out / "index.json").read_text())
    entries = {o["id"]: o for o in json.loads(manifest.read_text())["objects"]}
    _check_scene(out, index, entries)
    for o in index["objects"]:
        text = (out / o["file"]).read_text()
        include = f'<include file="{o["file"]}"/>'
        assert include in text.split("-->")[0]  # the comment at the top says how
        mujoco.MjModel.from_xml_path(str(out / o["file"]))  # still loads on its own
        # Done as the comment says, in a scene of one's own saved beside it: it stands.
        own = out / f"own-{o['name']}.xml"
        own.write_text('<mujoco><worldbody><geom name="ground" type="plane" size="1 1 0.1"/>'
                       f"</worldbody>{include}</mujoco>")
        m = mujoco.MjModel.from_xml_path(str(own))
        d = mujoco.MjData(m)
        for _ in range(250):
            mujoco.mj_step(m, d)
        rest = entries[o["id"]]["resting_pose"]["position"]
        assert abs(d.body(o["name"]).xpos[2] - rest[2]) < 0.001, o["id"]


def test_every_object_exports_and_loads_with_its_mass_and_inertia(small_manifest, tmp_path):
    _check_export(small_manifest, tmp_path, at_least=7)


@pytest.mark.slow
def test_every_default_manifest_object_exports_and_loads(tmp_path):
    """The issue's check on the real default manifest: `curate build` (48 objects, minutes of
    CoACD on 2 cores) into a temporary store, then every object exported and loaded."""
    from pathlib import Path

    from curate.build.recipe import build
    from curate.config import load_recipe

    recipe = load_recipe(Path(__file__).resolve().parents[1] / "manifests" / "default.toml")
    res = build(recipe, out=tmp_path / "default.manifest.json", store=tmp_path / "store", workers=2)
    _check_export(res.manifest_path, tmp_path, at_least=48)


@pytest.mark.parametrize("grid", [3, 4, 5])
def test_gripper_mjcf_matches_the_spec(tmp_path, grid):
    from curate.sim.mjcf import gripper_mjcf

    spec = EnvConfig(grid=grid).gripper_spec()
    m = mujoco.MjModel.from_xml_string(gripper_mjcf(spec))
    assert m.nu == spec.n_pins + 1  # the pins and the lift
    pins = [m.actuator(f"pin_{i}") for i in range(spec.n_pins)]
    assert all(np.allclose(a.forcerange, [-0.5, 0.5]) for a in pins)
    assert np.allclose(m.joint("pin_0").range, [0, spec.travel_m])
    assert m.geom("pin_0_tip").size[0] == pytest.approx(spec.tip_radius_m)
    wsg = mujoco.MjModel.from_xml_string(gripper_mjcf(EnvConfig(gripper="wsg50").gripper_spec()))
    assert np.allclose(wsg.actuator("jaw_0").forcerange, [-8.0, 8.0])
    assert np.allclose(wsg.geom("jaw_0_face").size * 2, [0.030, 0.023, 0.073])


def test_dropped_object_rests_without_drifting(manifest):
    env = PinPressionEnv(manifest, engine="mujoco")
    for oid in env.object_ids:
        env.reset(seed=0, options={"object": oid})
        e = env._engine
        rest = env._by_id[oid]["resting_pose"]["position"]
        # Lift it 2 cm and let it fall, then 2 s on the ground.
        e.data.qpos[e._obj_q + 2] += 0.02
        mujoco.mj_forward(e.model, e.data)
        for _ in range(2 * env.config.physics_hz):
            e.step()
        pos, quat = e.object_pose()
        assert abs(pos[2] - rest[2]) < 0.001, oid
        assert np.hypot(pos[0], pos[1]) < 0.001, oid  # it started centred on the grasp
        assert abs(quat[3]) > 0.9999, oid
        v = e.data.qvel[e.model.jnt_dofadr[e.model.joint("object_free").id]:][:6]
        assert np.abs(v[:3]).max() < 1e-3 and np.abs(v[3:]).max() < 0.02, oid  # at rest
    env.close()


def test_built_objects_dropped_come_to_rest(small_manifest):
    # The pipeline's objects (CoACD hulls, stable poses found on PyBullet) dropped 2 cm from
    # their resting pose settle back onto it on MuJoCo.
    env = PinPressionEnv(small_manifest, split="all", engine="mujoco")
    for oid in env.object_ids:
        env.reset(seed=0, options={"object": oid})
        e = env._engine
        p0, q0 = e.object_pose()
        e.data.qpos[e._obj_q + 2] += 0.02
        mujoco.mj_forward(e.model, e.data)
        for _ in range(2 * env.config.physics_hz):
            e.step()
        p, q = e.object_pose()
        assert np.hypot(*(p - p0)[:2]) < 0.002 and abs(p[2] - p0[2]) < 0.001, oid
        assert 2 * np.degrees(np.arccos(min(1.0, abs(float(np.dot(q, q0)))))) < 5.0, oid
    env.close()


def test_check_env_on_mujoco(manifest):
    from gymnasium.utils.env_checker import check_env

    e = gymnasium.make("curate/PinPression-v0", manifest=manifest, split="test", engine="mujoco")
    assert e.observation_space.shape == (observation_size(4),) == (2051,)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(e.unwrapped, skip_render_check=True)
    e.close()


@pytest.mark.parametrize("oid", ["simkit/box", "simkit/cylinder"])
def test_passive_holds_box_and_cylinder_on_mujoco(manifest, oid):
    env = PinPressionEnv(manifest, engine="mujoco")
    infos, _, obs = simkit.run_episode(env, get_policy("passive"), object_id=oid)
    last = infos[-1]
    assert last["success"] and last["lifted"] and last["Q1"] > 0
    assert last["penetration_m"] < 0.003
    snap = env.snapshot()
    assert snap["object_pose"]["position"][2] > 0.25 and snap["contacts"]
    assert all(c["pin"] >= 0 and c["force"] > 0 for c in snap["contacts"])
    # The rays see the object: the pins facing it report a short tip-surface distance.
    assert (np.abs(env.split_observation(obs)["pin_distance"]) < 0.005).sum() >= 4
    env.close()


def test_frictionless_box_is_not_held_on_mujoco(manifest):
    env = PinPressionEnv(manifest, engine="mujoco", object_lateral_friction=0.0)
    infos, _, _ = simkit.run_episode(env, get_policy("passive"), object_id="simkit/box")
    assert not infos[-1]["success"]
    assert env.snapshot()["object_pose"]["position"][2] < 0.05
    env.close()


@pytest.mark.parametrize("policy", ["passive", "wsg50"])
def test_engines_agree_on_box_and_cylinder(manifest, policy):
    pol = get_policy(policy)
    out = {}
    for engine in ("pybullet", "mujoco"):
        env = PinPressionEnv(manifest, engine=engine, gripper=pol.gripper)
        for oid in ("simkit/box", "simkit/cylinder"):
            infos, _, obs = simkit.run_episode(env, pol, object_id=oid)
            snap = env.snapshot()
            out[engine, oid] = (infos[-1], snap, env.split_observation(obs))
        env.close()
    for oid in ("simkit/box", "simkit/cylinder"):
        (a, sa, oa), (b, sb, ob) = out["pybullet", oid], out["mujoco", oid]
        assert a["success"] and b["success"] and a["mode"] == b["mode"] == "GtL", oid
        # Same final height (the grasp slipped no more on one engine than on the other).
        assert abs(sa["object_pose"]["position"][2] - sb["object_pose"]["position"][2]) < 0.005, oid
        # The same pins stopped on the object, at the same gap. (The gap, not each extension:
        # PyBullet's jaws may push the cylinder sideways before the far jaw arrives.)
        half = len(sa["pin_extensions"]) // 2
        gap_a, gap_b = (np.add(*np.split(np.array(x["pin_extensions"]), [half])) for x in (sa, sb))
        assert np.abs(gap_a - gap_b).max() < 0.003, oid
        if policy == "passive":
            # The rays hit the same object points (a pushed cylinder also turns: jaws only).
            assert np.abs(oa["pin_hit_object"] - ob["pin_hit_object"]).max() < 0.005, oid


def test_mujoco_episodes_are_deterministic(manifest):
    # The model is cached between episodes but every episode gets fresh MjData: the same
    # seed gives the same episode, in the same env or a new one.
    runs = []
    for k in (2, 1):
        env = PinPressionEnv(manifest, engine="mujoco")
        for _ in range(k):
            infos, rewards, obs = simkit.run_episode(env, get_policy("random"), seed=3, object_id="simkit/box")
            runs.append((rewards, obs))
        env.close()
    for rewards, obs in runs[1:]:
        assert rewards == runs[0][0] and np.array_equal(obs, runs[0][1])
