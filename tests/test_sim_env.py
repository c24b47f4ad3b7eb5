"""The gymnasium env: spaces and layout, check_env, episode modes, determinism, baselines."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
import simkit

import curate  # noqa: F401  (registers curate/PinPression-v0)
from curate.errors import CurateError
from curate.policies import get_policy
from curate.sim.env import EnvConfig, PinPressionEnv, observation_size, split_observation


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("simkit_env")
    mp = simkit.cache_env(root / "cache")
    yield simkit.primitive_manifest(root / "objects")
    mp.__exit__(None, None, None)


@pytest.fixture(scope="module")
def env(manifest):
    e = PinPressionEnv(manifest, split="all")
    yield e
    e.close()


def test_sizes():
    assert observation_size(4) == 519 + 14 + 3 + 11 + 32 * 47 == 2051
    assert observation_size(3) == 519 + 14 + 3 + 11 + 18 * (15 + 18)
    assert observation_size(5) == 519 + 14 + 3 + 11 + 50 * (15 + 50)


def test_spaces_and_layout(env):
    assert env.observation_space.shape == (2051,)
    assert env.action_space.shape == (34,)
    assert np.allclose(env.action_space.high[:32], 0.055) and np.allclose(env.action_space.high[32:], 1)
    obs, info = env.reset(seed=3, options={"object": "simkit/box"})
    assert obs.dtype == np.float32 and obs.shape == (2051,)
    assert info["object_id"] == "simkit/box" and info["dataset"] == "simkit"
    assert info["pointcloud"].shape == (1024, 3) and info["normals"].shape == (1024, 3)
    parts = env.split_observation(obs)
    snap = env.snapshot()
    assert np.allclose(parts["object_position"], snap["object_pose"]["position"], atol=1e-6)
    assert np.allclose(parts["gripper_position"], snap["gripper_pose"]["position"], atol=1e-6)
    # The feature is the cached geometric descriptor, never zeros.
    assert parts["object_feature"].std() > 0.1
    assert parts["stage"].tolist() == [1, 0, 0] and parts["step"].argmax() == 0
    assert np.array_equal(parts["pin_onehot"], np.eye(32))
    assert parts["pin_sign"].tolist() == [1.0] * 16 + [-1.0] * 16
    assert np.allclose(parts["pin_extension"], 0, atol=1e-4)
    # Rays: the 4 cm box is 3.5 cm from each face; the outer columns (x = +-2.8 cm) miss it
    # and report the whole 11 cm gap.
    x = parts["pin_tip_world"][:, 0]
    hit = np.abs(x) < 0.02
    high_rows = parts["pin_tip_world"][:, 2] > 0.055
    assert np.allclose(parts["pin_distance"][hit & ~high_rows], 0.035, atol=1e-3)
    assert np.allclose(parts["pin_distance"][~hit], 0.11, atol=1e-6)
    # Object-frame tips are world tips seen from the object.
    assert np.allclose(parts["pin_tip_object"][:, 2] + parts["object_position"][2], parts["pin_tip_world"][:, 2], atol=1e-5)
    assert set(split_observation(np.zeros((5, 2051))).keys()) >= {"pins", "object_feature"}
    with pytest.raises(CurateError):
        split_observation(np.zeros(2050))


def test_check_env(manifest):
    from gymnasium.utils.env_checker import check_env

    e = gymnasium.make("curate/PinPression-v0", manifest=manifest, split="test")
    with warnings.catch_warnings():
        # The action Box is in metres ([0, 0.055]) by the paper's definition, not [-1, 1].
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        # Positions and hit points are unbounded in principle (the object can fall anywhere).
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(e.unwrapped, skip_render_check=True)
    e.close()


def _act(targets: float, chi1: float, chi2: float) -> np.ndarray:
    return np.concatenate([np.full(32, targets), [chi1, chi2]]).astype(np.float32)


def test_gwl_gtl_and_ablation_modes(manifest):
    e = PinPressionEnv(manifest, split="test", mode="gwl")
    e.reset(seed=0)
    _, _, term, _, info = e.step(_act(0.055, 1, 0))
    assert not term and info["stage"] == "air" and info["mode"] == "GwL" and info["lifted"]
    assert info["r_grasp"] == 0.0 and info["r_effici"] < -10
    _, _, term, _, info = e.step(_act(0.055, 0, 1))
    assert term and info["stage"] == "done" and info["success"]
    assert info["r_grasp"] == pytest.approx(2000 + 1000 * info["Q1"] - 250 * info["T_grasp"] - 50 * info["T_lift"])
    assert info["T_grasp"] == pytest.approx(0.25) and info["T_lift"] == pytest.approx(2.0, abs=0.01)
    e.close()

    e = PinPressionEnv(manifest, split="test", mode="gtl")
    e.reset(seed=0)
    _, _, term, _, info = e.step(_act(0.055, 1, 0))
    assert term and info["mode"] == "GtL"
    e.close()

    e = PinPressionEnv(manifest, split="test", mode="chi1_0", max_steps=2)
    e.reset(seed=0)
    _, _, term, _, info = e.step(_act(0.055, 1, 0))
    assert not term and info["stage"] == "ground" and not info["lifted"] and info["mode"] is None
    _, _, term, _, info = e.step(_act(0.055, 1, 0))
    assert term and info["mode"] == "GtL" and info["step"] == 2
    e.close()

    e = PinPressionEnv(manifest, split="test", mode="chi1_1")
    e.reset(seed=0)
    _, _, term, _, info = e.step(_act(0.0, 0, 0))
    assert not term and info["stage"] == "air" and info["mode"] == "GwL"
    e.close()


def test_determinism(manifest):
    def trajectory():
        e = PinPressionEnv(manifest, split="all", yaw_range_deg=30)
        pol = get_policy("random")
        obs, info = e.reset(seed=11)
        pol.reset(11)
        out = [obs.tobytes()]
        done = False
        while not done:
            obs, r, term, trunc, info = e.step(pol.act(obs))
            out.append(obs.tobytes() + np.float64(r).tobytes())
            done = term or trunc
        out.append(repr(e.snapshot()).encode())
        e.close()
        return out, info["object_id"]

    a, oid_a = trajectory()
    b, oid_b = trajectory()
    assert oid_a == oid_b and len(a) == 13
    assert a == b


def test_splits_and_bad_input(manifest):
    assert PinPressionEnv(manifest, split="train").object_ids == ["simkit/cylinder"]
    assert PinPressionEnv(manifest, split="tag:chal-t").object_ids == ["simkit/cylinder"]
    assert PinPressionEnv(manifest, split="all").object_ids == ["simkit/box", "simkit/cylinder"]
    with pytest.raises(CurateError, match="no objects"):
        PinPressionEnv(manifest, split="tag:chal-h")
    with pytest.raises(CurateError):
        PinPressionEnv(manifest, mode="fly")
    e = PinPressionEnv(manifest, split="test")
    with pytest.raises(CurateError, match="not in split"):
        e.reset(options={"object": "simkit/cylinder"})
    e.reset(seed=0)
    with pytest.raises(CurateError, match="34 finite"):
        e.step(np.zeros(33))
    e.close()


def test_baseline_registry():
    assert get_policy("passive").gripper == "pin"
    assert get_policy("wsg50").gripper == "wsg50"
    r = get_policy("random")
    r.reset(5)
    a1 = r.act(np.zeros(2051, np.float32))
    r.reset(5)
    assert np.array_equal(a1, r.act(np.zeros(2051, np.float32)))
    assert a1.shape == (34,) and a1[:32].max() <= 0.055
    assert 0.0 <= a1[32] <= 1.0 and a1[33] == 0  # chi1 random, chi2 never raised
    assert get_policy("passive").act(np.zeros(observation_size(5), np.float32)).shape == (52,)
    with pytest.raises(CurateError, match="unknown policy"):
        get_policy("sac-best")


def test_config_fields_documented():
    import dataclasses
    import inspect

    src = inspect.getsource(EnvConfig)
    for f in dataclasses.fields(EnvConfig):
        assert f'{f.name}:' in src
    assert EnvConfig().drive_force() == 0.5
    assert EnvConfig(force_mode="total").drive_force() == pytest.approx(0.5 / 16)
    assert EnvConfig(gripper="wsg50").drive_force() == pytest.approx(8.0)
    assert EnvConfig().resolved_physics_hz() == 240
    assert EnvConfig(gripper="wsg50").resolved_physics_hz() == 480
    assert EnvConfig(gripper="wsg50", physics_hz=240).resolved_physics_hz() == 240


def test_fixed_yaw_option(manifest):
    e = PinPressionEnv(manifest, split="test", yaw_range_deg=50)
    obs, info = e.reset(seed=0, options={"yaw_deg": 30.0})
    assert info["yaw_deg"] == 30.0
    q = e.split_observation(obs)["object_quaternion"]
    assert np.degrees(2 * np.arctan2(q[2], q[3])) == pytest.approx(30.0, abs=0.5)
    _, info = e.reset(seed=0)
    assert -50 <= info["yaw_deg"] <= 50 and info["yaw_deg"] != 30.0
    e.close()


@pytest.mark.parametrize("grid", [3, 5])
def test_other_grids(manifest, grid):
    e = PinPressionEnv(manifest, split="test", grid=grid)
    n = 2 * grid * grid
    assert e.action_space.shape == (n + 2,)
    obs, _ = e.reset(seed=0)
    assert obs.shape == (observation_size(grid),) == e.observation_space.shape
    obs, _, term, _, info = e.step(get_policy("passive-1step").act(obs))
    assert term and np.array_equal(e.split_observation(obs)["pin_onehot"], np.eye(n))
    if grid == 5:
        assert info["success"]
    else:
        # 3x3 over the 4 cm box: only the middle column touches, 2 pins a side. At 0.5 N per pin
        # that is 2 x 0.2 x 1 N = 0.4 N of friction against 0.49 N of weight: it must slip.
        assert not info["success"]
        e.reset(seed=0)
        e.step(np.concatenate([np.full(n, 0.055), [0.0, 0.0]]))
        touching = {c["pin"] for c in e.snapshot()["contacts"]}
        assert len(touching) == 4
    e.close()


def _episode(env, policy, object_id, seed):
    from curate.evaluation.episode import run_episode

    res = run_episode(env, policy, object_id, seed, 0)
    ext = env._exit_extensions if env._exit_extensions is not None else env._engine.slot_extensions()
    return res, np.asarray(ext), env._exit_extensions is not None


class _OpenLift:
    """Lifts at once with every pin retracted: the object stays on the ground."""

    name = "open-lift"
    gripper = "pin"

    def reset(self, seed):
        pass

    def act(self, obs):
        return np.concatenate([np.zeros(32), [1.0, 1.0]]).astype(np.float32)


def test_exit_check_does_not_depend_on_what_looked_before_it(manifest):
    """The reach bound reads the gripper's boxes after forward kinematics, so a ``snapshot()``
    between physics steps (the log's /motion ticks; a replay's every tick) does not move it,
    and a replay stops at the tick its run stopped at."""
    env = PinPressionEnv(manifest, split="all", config=EnvConfig(early_exit=False))
    env.reset(seed=7, options={"object": env.object_ids[0]})
    pairs = []

    def look(e):
        before = e._engine.reach_gap()
        e.snapshot()
        pairs.append((before, e._engine.reach_gap()))

    env.physics_hook = look
    env.step(_OpenLift().act(None))
    env.close()
    rising = [b for b, _ in pairs]
    assert len(set(rising)) > 10  # the gripper rose during these ticks
    assert all(a == b for a, b in pairs)


@pytest.mark.parametrize("policy", ["open-lift", "passive"])
def test_early_exit_gives_the_exact_outcome(manifest, policy):
    """A certain failure stops early and reports what the full lift reports; a held object
    never takes the exit (docs/physics.md, "Early exit")."""
    pol = _OpenLift() if policy == "open-lift" else get_policy(policy)
    runs = {}
    for exit_on in (False, True):
        env = PinPressionEnv(manifest, split="all", config=EnvConfig(early_exit=exit_on))
        runs[exit_on] = _episode(env, pol, env.object_ids[0], 7)
        env.close()
    (a, ext_a, took_a), (b, ext_b, took_b) = runs[False], runs[True]
    assert not took_a
    assert took_b == (policy == "open-lift")
    assert a["success"] == (policy == "passive")
    for k in ("success", "Q1", "T_grasp", "T_lift", "mode", "steps", "penetration_m"):
        assert a[k] == b[k], k
    assert np.allclose(ext_a, ext_b, atol=1e-6)
    assert b["return"] == pytest.approx(a["return"], abs=1e-6)
