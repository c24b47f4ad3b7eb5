"""The RL trainer: networks, vector-critic targets, buffers, curriculum, checkpoints, resume."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import KILL_STARTS, Killable

from curate.rl.ablations import ABLATIONS, RewardWeights, step_rewards
from curate.rl.buffers import MixedSampler, ObjectTable, ReplayBuffer, bytes_per_transition
from curate.rl.networks import Actor, ObsLayout
from curate.rl.sac import vector_targets

torch.set_num_threads(1)


def _tiny_cfg(manifest: Path, out: Path, **kw):
    from curate.rl.train import TrainConfig

    base = dict(manifest=str(manifest), out=str(out), steps=36, workers=0, warm_start="none",
                val_split="", final_eval=False, progress=False, learning_starts=8, utd=4.0,
                self_buffer=2000, pre_buffer=20, log_share=0.2, split="all", checkpoint_s=1e9)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def tiny_run(small_manifest: Path, tmp_path_factory: pytest.TempPathFactory):
    """A few hundred SAC updates over the whole curriculum, in-process."""
    from curate.rl.sac import SACConfig
    from curate.rl.train import Trainer

    out = tmp_path_factory.mktemp("tiny") / "run"
    tr = Trainer(_tiny_cfg(small_manifest, out, utd=2.0), SACConfig(batch_size=16, hidden=64))
    before = {k: v.clone() for k, v in tr.sac.state_dict().items()}
    report = tr.run()
    return tr, before, report, out


def test_vector_targets_by_hand():
    reward = torch.tensor([[1.0, -0.1], [0.0, -0.2]])
    done = torch.tensor([0.0, 1.0])
    q1 = torch.tensor([[2.0, -1.0], [5.0, 0.0]])   # sums 1.0, 5.0
    q2 = torch.tensor([[0.5, 0.0], [9.0, -1.0]])   # sums 0.5, 8.0
    logp = torch.tensor([-2.0, 3.0])
    y = vector_targets(reward, done, q1, q2, logp, alpha=0.1, gamma=0.9)
    # Sample 0: twin 2 has the smaller total; y_g = 1 + 0.9 (0.5 + 0.2), y_e = -0.1 + 0.9 * 0.
    # Sample 1: terminal, so the targets are the rewards alone.
    assert torch.allclose(y, torch.tensor([[1.63, -0.1], [0.0, -0.2]]))


def test_buffer_fifo_capacity_and_proportions():
    lay = ObsLayout()
    buf = ReplayBuffer(5, lay)
    k = lay.compact_size()
    for i in range(8):
        buf.add(np.full(k, i, np.float32), np.zeros(34), np.zeros(2), np.zeros(k), 0.0, 0)
    assert len(buf) == 5 and buf.added == 8
    assert sorted(buf.order.tolist()) == [3, 4, 5, 6, 7]          # the 3 oldest went first
    assert sorted(buf.obs[:, 0].tolist()) == [3, 4, 5, 6, 7]
    big, small = ReplayBuffer(50, lay), ReplayBuffer(5, lay)
    for b, v in ((big, 1.0), (small, 2.0)):
        for _ in range(b.capacity):
            b.add(np.zeros(k), np.zeros(34), np.full(2, v), np.zeros(k), 0.0, 0)
    table = ObjectTable()
    table.add("x", np.zeros(512))
    s = MixedSampler([big, small], table, lay, seed=0)
    n = sum(int((s.sample(100).reward[:, 0] == 2.0).sum()) for _ in range(60))
    assert abs(n / 6000 - 5 / 55) < 0.015                         # capacity-proportional
    assert s.sample(8).obs.shape == (8, lay.size)
    assert bytes_per_transition(lay) == 4 * (2 * 515 + 34 + 4) + 9


def test_compact_observation_round_trip(small_manifest: Path):
    from curate.sim.env import PinPressionEnv

    env = PinPressionEnv(small_manifest, split="all")
    obs, _ = env.reset(seed=0)
    env.close()
    lay = ObsLayout()
    c = lay.compact(obs)
    back = lay.expand(torch.as_tensor(c)[None], torch.as_tensor(obs[lay.feature_slice])[None])
    assert torch.equal(back[0], torch.as_tensor(obs))


def test_reward_split_matches_env(small_manifest: Path):
    from curate.policies import get_policy
    from curate.sim.env import PinPressionEnv

    env = PinPressionEnv(small_manifest, split="all", mode="gwl")
    pol = get_policy("scripted:all-2-air2")
    obs, _ = env.reset(seed=1)
    pol.reset(1)
    done = False
    while not done:
        obs, r, done, _, info = env.step(pol.act(obs))
        rg, re = step_rewards(info, done, RewardWeights())
        assert rg == pytest.approx(info["r_grasp"]) and re == pytest.approx(info["r_effici"])
        assert rg + re == pytest.approx(r)
    assert info["mode"] == "GwL"
    env.close()


def test_tiny_run_changes_every_network(tiny_run):
    tr, before, _report, _ = tiny_run
    after = tr.sac.state_dict()
    for prefix in ("actor.", "q1.", "q2.", "q1_target.", "q2_target.", "log_alpha"):
        keys = [k for k in after if k.startswith(prefix) and after[k].dtype.is_floating_point
                and not k.endswith(("mask", "scale"))]
        assert keys, prefix
        assert any(not torch.equal(before[k], after[k]) for k in keys), f"{prefix} did not change"
        assert all(torch.isfinite(after[k]).all() for k in keys)
    assert tr.progress.updates >= 100


def test_curriculum_stages_in_order(tiny_run):
    tr, _, _, out = tiny_run
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    collected = [r for r in rows if r["stage"] == "pre-collect"]
    rows = [r for r in rows if r["stage"] != "pre-collect"]
    stages = [r["stage"] for r in rows]
    first = {s: stages.index(s) for s in ("1", "pre", "2")}
    assert first["1"] < first["pre"] < first["2"]
    assert stages == sorted(stages, key=lambda s: ("1", "pre", "2").index(s))
    # The pre-collected buffer is filled after the air-only stage, before stage 2.
    assert collected and all(r["demo"] for r in collected)
    modes = {r["stage"]: set() for r in rows}
    for r in rows:
        modes[r["stage"]].add(r["mode"])
    assert modes["1"] <= {"GtL"} and modes["pre"] <= {"GwL", "GtL"}
    budgets = tr.budgets()
    assert all(tr.progress.stage_steps[s] >= budgets[s] for s in budgets)
    assert len(tr.pre_buf) == tr.pre_buf.capacity == tr.progress.pre_collected
    assert (out / "pre_actor.safetensors").is_file() and (out / "stage1.safetensors").is_file()
    assert (out / "policy.safetensors").is_file() and (out / "curve.png").is_file()
    assert list((out / "mcap").glob("*.mcap")), "a sampled share of episodes goes to MCAP"
    assert list((out / "tb").iterdir()), "TensorBoard scalars"


def test_checkpoint_round_trip_gives_identical_action(tiny_run, small_manifest: Path):
    from curate.rl import load_policy
    from curate.rl.policy import SACPolicy
    from curate.sim.env import PinPressionEnv

    tr, _, _, out = tiny_run
    from curate.rl import checkpoint as ck

    ck.save_policy(tr)
    env = PinPressionEnv(small_manifest, split="all")
    obs, _ = env.reset(seed=3)
    env.close()
    a1 = SACPolicy(tr.sac.actor).act(obs)
    pol = load_policy(out)
    assert np.array_equal(a1, pol.act(obs))
    assert np.array_equal(pol.act(obs), pol.act(obs))      # deterministic: the mean action
    with pytest.raises(Exception, match="not a policy folder"):
        load_policy(out / "tb")


def test_end_to_end_mode_trains_the_encoder(small_manifest: Path, tmp_path: Path):
    from curate.rl.sac import SACConfig
    from curate.rl.train import Trainer

    tr = Trainer(_tiny_cfg(small_manifest, tmp_path / "e2e", steps=6, stage="1", utd=1.0, learning_starts=4,
                           end_to_end=True, e2e_points=64, e2e_k=8, tensorboard=False, log_share=0.0),
                 SACConfig(batch_size=4, hidden=32))
    before = {k: v.clone() for k, v in tr.sac.encoder.state_dict().items()}
    tr.run()
    after = tr.sac.encoder.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before if after[k].dtype.is_floating_point)
    from curate.rl import load_policy

    pol = load_policy(tmp_path / "e2e")
    assert pol.encoder is not None


@pytest.mark.parametrize("start", KILL_STARTS)
def test_resume_after_sigkill(small_manifest: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                              start: str):
    out = tmp_path / "killed"
    args = ["train", "--manifest", str(small_manifest), "--out", str(out),
            "--steps", "36", "--workers", "0", "--warm-start", "none", "--val-split", "", "--no-final-eval",
            "--no-progress", "--learning-starts", "8", "--batch-size", "8", "--hidden", "32",
            "--checkpoint-s", "0", "--split", "all", "--no-tensorboard", "--log-share", "0",
            "--pre-buffer", "20", "--checkpoint-dir", str(tmp_path / "cache" / "killed")]
    run = Killable(start, args, tmp_path)
    deadline = time.time() + 300
    progress = out / "progress.json"
    while time.time() < deadline:
        if progress.is_file():
            try:
                steps = sum(json.loads(progress.read_text())["stage_steps"].values())
            except (json.JSONDecodeError, KeyError):
                steps = 0
            if steps >= 12:
                break
        if not run.alive():
            pytest.fail(run.failure("training exited early"))
        time.sleep(0.2)
    run.kill()
    killed_at = json.loads(progress.read_text())
    # The full checkpoint lives outside the run folder, where --checkpoint-dir put it.
    assert (tmp_path / "cache" / "killed" / "LATEST").is_file() and not (out / "checkpoint").exists()
    # Without --resume the folder is refused, never overwritten (checked in-process: the CLI's
    # answer is the same, and a third interpreter start-up costs seconds).
    from curate.cli import main

    capsys.readouterr()
    assert main(args) == 2 and "--resume" in capsys.readouterr().err
    assert json.loads(progress.read_text()) == killed_at
    r = run.resume()
    assert r.returncode == 0, r.stderr[-2000:]
    done = json.loads(progress.read_text())
    assert done["episodes"] > killed_at["episodes"]
    assert sum(done["stage_steps"].values()) >= 36
    assert all(done["stage_done"].values())
    assert [st["from"] for st in done["stretches"]] == ["start", "full"]   # resumed from the cache
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    rows = [r for r in rows if r["stage"] != "pre-collect"]
    assert [r["episode"] for r in rows][: killed_at["episodes"]] == list(range(killed_at["episodes"]))


def test_ablations_are_the_paper_rows():
    names = set(ABLATIONS)
    for need in ("chi1_0", "chi1_1", "no_G", "no_Q1", "no_r_time", "no_r_len", "no_r_step", "no_o", "no_g",
                 "no_f", "f_only", "no_world", "no_onehot", "no_pin_positions", "no_curriculum", "no_pre",
                 "no_curriculum_no_pre", "reward_curriculum"):
        assert need in names
    lay = ObsLayout()
    m = lay.input_mask(("f",))
    assert m[: lay.o_size + lay.g_size].all() and not m[lay.o_size + lay.g_size:].any()
    a = Actor(lay, 32, lay.input_mask(("f",)))
    obs = torch.rand(2, lay.size)
    obs2 = obs.clone()
    obs2[:, lay.o_size + lay.g_size:] = torch.rand(2, lay.size - lay.o_size - lay.g_size)
    assert torch.equal(a(obs)[0], a(obs2)[0])                # the pins are invisible without f


def test_scripted_all1_is_passive_1step(small_manifest: Path):
    """scripted:all-1 is the first, one-step passive baseline (``passive-1step``)."""
    from curate.policies import get_policy
    from curate.sim.env import PinPressionEnv

    env = PinPressionEnv(small_manifest, split="all")
    obs, _ = env.reset(seed=0)
    env.close()
    assert np.array_equal(get_policy("scripted:all-1").act(obs), get_policy("passive-1step").act(obs))


def test_resume_from_committed_files_alone(tiny_run, tmp_path: Path):
    """Another machine has only the committed files: it goes on with empty buffers."""
    import shutil

    from curate.rl.sac import SACConfig
    from curate.rl.train import Trainer

    tr, _, _, out = tiny_run
    moved = tmp_path / "moved"
    moved.mkdir()
    for name in ("config.json", "progress.json", "resume.safetensors", "policy.safetensors",
                 "pre_actor.safetensors", "stage1.safetensors"):
        shutil.copy(out / name, moved / name)
    before = json.loads((moved / "progress.json").read_text())
    cfg = _tiny_cfg(Path(tr.cfg.manifest), moved, stage="2", steps=before["stage_steps"]["2"] + 6, resume=True,
                    tensorboard=False, log_share=0.0)
    probe = Trainer(cfg, SACConfig(batch_size=16, hidden=64))
    from safetensors.torch import load_file

    from curate.rl import checkpoint as ck

    assert ck.load(probe) == "committed"
    committed = load_file(str(moved / "resume.safetensors"))
    for k, v in probe.sac.q1.state_dict().items():
        assert torch.equal(v, committed[f"q1.{k}"])
        assert torch.equal(probe.sac.q1_target.state_dict()[k], v)   # targets rebuilt from the critics
    tr2 = Trainer(cfg, SACConfig(batch_size=16, hidden=64))
    tr2.run()
    after = json.loads((moved / "progress.json").read_text())
    assert after["stage_steps"]["2"] >= before["stage_steps"]["2"] + 6
    assert after["episodes"] > before["episodes"]
    # The pre-collected buffer was not committed: it is collected again with the committed
    # air-only actor, and the stretch says what the resume lost.
    assert len(tr2.pre_buf) == tr2.pre_buf.capacity
    assert after["stretches"][-1]["from"] == "committed" and after["stretches"][-1]["lost"]
    assert after["stretches"][-1]["transitions"] >= 6
    # Without the air-only actor there is no way to rebuild it: said, not skipped.
    (moved / "pre_actor.safetensors").unlink()
    shutil.rmtree(moved / "checkpoint")
    tr3 = Trainer(_tiny_cfg(Path(tr.cfg.manifest), moved, stage="2", steps=after["stage_steps"]["2"] + 6,
                            resume=True, tensorboard=False, log_share=0.0), SACConfig(batch_size=16, hidden=64))
    with pytest.raises(Exception, match="without pre"):
        tr3.run()


# ------------------------------------------------------------------------------------------
# The trainer's fixes (issue #16): entropy against reward, chi heads, applied actions, the
# UTD ratio, paired validation, budgets on a finished run.
def test_entropy_bonus_is_a_small_share_of_the_success_gap():
    from curate.rl.sac import SAC, SUCCESS_GAP, SACConfig

    cfg = SACConfig()
    lay = ObsLayout()
    torch.manual_seed(0)
    sac = SAC(lay, cfg)
    obs = torch.randn(256, lay.size) * 0.05
    _, logp, _ = sac.actor.sample(obs)
    h0 = float(-logp.detach().mean())
    gap = SUCCESS_GAP * cfg.reward_scale
    assert 15.0 < h0 < 30.0                                   # a fresh actor: about 22.6 nats
    assert cfg.alpha_init * h0 <= 0.05 * gap                  # 5% of what success is worth
    assert cfg.alpha_max * lay.action_size <= 0.05 * gap      # the cap holds at the -A target
    assert sac.alpha_opt.param_groups[0]["lr"] == cfg.alpha_lr != 0
    # alpha never rises over its cap, whatever the entropy does.
    with torch.no_grad():
        sac.log_alpha.fill_(float(np.log(cfg.alpha_max)) + 1.0)
    k = lay.compact_size()
    buf = ReplayBuffer(64, lay)
    for i in range(64):
        buf.add(np.random.default_rng(i).normal(0, 0.01, k), np.full(34, 0.01), np.zeros(2), np.zeros(k), 1.0, 0)
    table = ObjectTable()
    table.add("x", np.zeros(512))
    out = sac.update(MixedSampler([buf], table, lay, 0).sample(16))
    assert sac.alpha <= cfg.alpha_max * (1 + 1e-6)
    assert "entropy/alpha_x_H" in out and "entropy/share_of_success_gap" in out


def test_fresh_actor_fires_chi_at_the_configured_rate():
    from curate.rl.sac import SAC, SACConfig

    lay = ObsLayout()
    torch.manual_seed(1)
    sac = SAC(lay, SACConfig(chi1_init_p=0.15, chi2_init_p=0.05))
    obs = torch.randn(4000, lay.size) * 0.05
    u, _, mean_u = sac.actor.sample(obs, generator=torch.Generator().manual_seed(0))
    fired = (u[:, lay.n_pins:] > 0).float().mean(0)
    assert abs(float(fired[0]) - 0.15) < 0.03 and abs(float(fired[1]) - 0.05) < 0.02
    assert (mean_u[:, lay.n_pins:] < 0).all()                 # the mean action waits


def _step_env(env, seed: int, chi1: float, chi2: float):
    obs, _ = env.reset(seed=seed)
    a = np.concatenate([np.full(env.n_pins, 0.07), [chi1, chi2]]).astype(np.float32)  # pins past travel
    return env.step(a)[4]


def test_info_reports_the_action_the_mode_applied(small_manifest: Path):
    from curate.sim.env import PinPressionEnv

    cases = [("gtl", 0.9, 0.1, (0.9, 1.0)),        # gtl: chi1 alone ends, as chi1 + chi2 in gwl
             ("chi1_1", 0.1, 0.1, (1.0, 0.1)),     # forced lift at step 0
             ("chi1_0", 0.9, 0.1, (0.0, 0.1)),     # lift dropped
             ("gwl", 0.9, 0.1, (0.9, 0.1))]        # left alone: the raw values
    for mode, c1, c2, want in cases:
        env = PinPressionEnv(small_manifest, split="all", mode=mode)
        info = _step_env(env, 0, c1, c2)
        env.close()
        applied = info["applied_action"]
        assert applied.shape == (env.n_pins + 2,)
        assert np.allclose(applied[:env.n_pins], 0.055)       # clipped to the travel
        assert tuple(np.round(applied[env.n_pins:], 6)) == pytest.approx(want), mode


def test_rollouts_store_the_applied_action(small_manifest: Path):
    from curate.rl.rollout import Runner, Task, WorkerSpec
    from curate.sim.env import EnvConfig

    lay = ObsLayout()
    spec = WorkerSpec(str(small_manifest), "all", dataclasses_asdict(EnvConfig()), dataclasses_asdict(lay),
                      32, (), "", "")
    r = Runner(spec, 0, 0)
    try:
        oid = r.env.object_ids[0]
        out = r.run(Task(episode=0, stage="1", object_id=oid, seed=0, mode="gtl", policy="scripted:all-1"))
    finally:
        r.close()
    # scripted:all-1 raises chi1 at once; in gtl that ended the episode, stored as chi1 + chi2.
    assert len(out.action) == 1 and out.action[0, lay.n_pins + 1] == 1.0


def dataclasses_asdict(x):
    import dataclasses

    return dataclasses.asdict(x)


def test_updates_per_transition_is_a_real_ratio(small_manifest: Path, tmp_path: Path):
    from curate.rl.sac import SACConfig
    from curate.rl.train import Trainer

    tr = Trainer(_tiny_cfg(small_manifest, tmp_path / "utd", stage="1", utd=0.5, learning_starts=0,
                           tensorboard=False, log_share=0.0), SACConfig(batch_size=4, hidden=32))
    tr.self_buf.add(np.zeros(tr.layout.compact_size()), np.zeros(34), np.zeros(2),
                    np.zeros(tr.layout.compact_size()), 1.0, 0)
    tr.publish = lambda: None
    for _ in range(7):
        tr.learn(1)                  # 1-step episodes: round(0.5) = 0 would make no update
    assert tr.progress.updates == 3 and tr.progress.update_credit == pytest.approx(0.5)
    tr.cfg.utd = 1.0
    tr.learn(5)
    assert tr.progress.updates == 3 + 5  # (0.5 + 5) whole updates: 5, credit 0.5 kept
    assert "upd" in tr.postfix() and tr.postfix()["upd"] == "8"


def test_validation_is_paired_against_passive():
    from curate.rl.validation import paired_counts

    a = [True, True, False, False, True]
    b = [True, False, True, False, False]
    assert paired_counts(a, b) == (2, 1)
    assert paired_counts(a, None) == (0, 0)
    from curate.rl.train import TrainConfig

    cfg = TrainConfig()
    assert len(cfg.val_yaws) * 19 >= 76                       # unseen:pybullet x 4 yaws


def test_more_steps_on_a_finished_run_extend_stage_2(tiny_run):
    tr, _, _, _ = tiny_run
    p = tr.progress
    assert all(p.stage_done.values())
    old = dict(p.stage_steps)
    tr.cfg.steps = sum(old.values()) + 40
    b = tr.budgets()
    assert b["1"] == old["1"] and b["pre"] == old["pre"]      # finished stages keep their steps
    assert b["2"] == old["2"] + 40


def test_full_checkpoints_come_once_per_interval(small_manifest: Path, tmp_path: Path, monkeypatch):
    """After a timed checkpoint the timer restarts: the next episodes do not save again (they
    once did, every episode, once the first interval had passed)."""
    from curate.rl import checkpoint as ck
    from curate.rl.sac import SACConfig
    from curate.rl.train import Trainer

    saves = []
    real = ck.save
    monkeypatch.setattr(ck, "save", lambda tr: (saves.append(sum(tr.progress.stage_steps.values())), real(tr)))
    tr = Trainer(_tiny_cfg(small_manifest, tmp_path / "ck", stage="1", steps=16, checkpoint_s=3600.0,
                           tensorboard=False, log_share=0.0), SACConfig(batch_size=4, hidden=32))
    tr._last_ckpt -= 7200.0          # the first interval is over before the first episode
    tr.run()
    assert tr.progress.episodes >= 3
    assert len(saves) == 3           # the timed one, the stage's end, the run's end


def test_q_filter_keeps_only_demonstrations_the_critic_prefers():
    from curate.rl.sac import SAC, SACConfig

    lay = ObsLayout()
    torch.manual_seed(0)
    sac = SAC(lay, SACConfig(hidden=32, bc_q_filter=True))

    class FirstAction(torch.nn.Module):
        """Q = (a_0, 0): the critics prefer a larger first action."""

        def forward(self, obs, a):
            return torch.stack([a[:, 0], torch.zeros_like(a[:, 0])], dim=1)

    sac.q1, sac.q2 = FirstAction(), FirstAction()
    obs = torch.zeros(3, lay.size)
    mean = torch.zeros(3, lay.action_size)
    demo = torch.zeros(3, lay.action_size)
    demo[:, 0] = torch.tensor([0.5, -0.5, 0.0])
    assert sac.q_filter(obs, demo, mean).tolist() == [True, False, False]


def test_q_filter_drops_the_clone_term_where_the_actor_is_better():
    from curate.rl.sac import SAC, SACConfig

    lay = ObsLayout()
    k = lay.compact_size()
    buf = ReplayBuffer(32, lay)
    for _ in range(32):
        buf.add(np.zeros(k), np.full(34, 0.01), np.zeros(2), np.zeros(k), 1.0, 0, demo=True)
    table = ObjectTable()
    table.add("x", np.zeros(512))
    batch = MixedSampler([buf], table, lay, 0).sample(16)
    for q_filter in (False, True):
        torch.manual_seed(0)
        sac = SAC(lay, SACConfig(hidden=32, bc_q_filter=q_filter))
        # The critics rate every demonstration below the actor's own action.
        sac.q_filter = lambda obs, d, m: torch.zeros(len(obs), dtype=torch.bool)
        out = sac.update(batch)
        assert ("loss/bc" in out) is (not q_filter)
        if q_filter:
            assert out["bc/kept_share"] == 0.0


def test_demo_strategies_pick_the_warm_start_episodes(small_manifest: Path, tmp_path: Path):
    from curate.errors import CurateError
    from curate.rl.train import Trainer

    tr = Trainer(_tiny_cfg(small_manifest, tmp_path / "a", demo_strategies=["press10-2", "all-3"]))
    assert tr.demo_strategy_names() == ["all-3", "press10-2"]
    with pytest.raises(CurateError, match="no-such"):
        Trainer(_tiny_cfg(small_manifest, tmp_path / "b", demo_strategies=["no-such"]))


def test_scripted_warm_start_clones_one_strategy_and_caches_its_episodes(small_manifest: Path, tmp_path: Path,
                                                                         monkeypatch: pytest.MonkeyPatch):
    """--warm-start scripted: one episode per train object, strategy and demo yaw; the actor is
    cloned on the held ones of the chosen strategy, and a second run reads the episodes back
    from the cache instead of running them."""
    from curate.rl.sac import SACConfig
    from curate.rl.train import Trainer

    monkeypatch.setenv("CURATE_CACHE_DIR", str(tmp_path / "cache"))
    # The train split's 4 objects: the demonstrations are per train object.
    kw = dict(warm_start="scripted", demo_strategies=["all-1", "bottom1-2"], demo_yaws=[0.0], bc_updates=3,
              critic_warmup_updates=2, stage="1", steps=4, log_share=0.0, tensorboard=False, split="train")
    tr = Trainer(_tiny_cfg(small_manifest, tmp_path / "a", **kw), SACConfig(batch_size=8, hidden=32))
    tr.run()
    ws = json.loads((tmp_path / "a" / "warm_start.json").read_text())
    n_objects = len(tr.train_ids)
    assert ws["source"] == "scripted" and ws["episodes"] == 2 * n_objects
    assert 0 < ws["cloned_episodes"] <= n_objects  # the one chosen strategy, where it held
    assert len({p for v in ws["chosen"].values() for p in v}) == 1
    assert (tmp_path / "a" / "warm_start.safetensors").is_file()
    again = Trainer(_tiny_cfg(small_manifest, tmp_path / "b", **kw), SACConfig(batch_size=8, hidden=32))
    again.pool = None  # a cache miss would need the pool: none is there
    assert [o.result["success"] for o in again.demonstrations()] == [o["success"] for o in
        (json.loads(x) for x in (tmp_path / "a" / "episodes.jsonl").read_text().splitlines()) if o["demo"]]
