"""``EnvConfig.yaw_offset_deg`` (fixed robustness offsets) and the fields a table records only
when they are set."""

from __future__ import annotations

import dataclasses

import pytest
import simkit

from curate.evaluation.eval import RECORDED_WHEN_SET, SWEEPS, env_config_dict
from curate.sim.env import EnvConfig, PinPressionEnv


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    root = tmp_path_factory.mktemp("yaw_offset")
    mp = simkit.cache_env(root / "cache")
    yield simkit.primitive_manifest(root / "objects")
    mp.__exit__(None, None, None)


def test_offset_adds_to_the_seeded_yaw_and_leaves_an_explicit_one(manifest):
    draws = {}
    for off in (0.0, 15.0):
        env = PinPressionEnv(manifest, split="all", config=EnvConfig(yaw_range_deg=10.0, yaw_offset_deg=off))
        _, info = env.reset(seed=3, options={"object": "simkit/box"})
        draws[off] = info["yaw_deg"]
        _, info = env.reset(seed=3, options={"object": "simkit/box", "yaw_deg": 2.0})
        assert info["yaw_deg"] == 2.0  # replays give the logged yaw, offset included
        env.close()
    assert draws[15.0] == pytest.approx(draws[0.0] + 15.0)
    assert SWEEPS["yaw-offset"][0] == "yaw_offset_deg"


def test_fields_added_later_are_recorded_only_when_set():
    d = env_config_dict(EnvConfig())
    assert not RECORDED_WHEN_SET & set(d)
    assert set(d) == {f.name for f in dataclasses.fields(EnvConfig)} - RECORDED_WHEN_SET
    d = env_config_dict(EnvConfig(gripper="wsg50", fingers="imprint", yaw_offset_deg=5.0))
    assert d["fingers"] == "imprint" and d["yaw_offset_deg"] == 5.0 and "imprint_yaw_deg" not in d
    # a reader fills what is absent with its default
    assert EnvConfig(**env_config_dict(EnvConfig())) == EnvConfig()
