"""Generator -> LeRobotDataset -> clip loader, normalisation, and every bad input of the data layer."""

import json

import numpy as np
import pytest
import torch

from hclsm.data import generate as gen
from hclsm.data.clips import DatasetError, PushTClips, open_lerobot
from hclsm.data.features import ENV_STATE_KEY, PUSHT_FEATURES
from hclsm.data.normalize import ActionNormalizer
from hclsm.envs import pusht_sim as ps

from .conftest import TINY_EPISODES, TINY_LEN, TINY_SEED


def test_writer_loader_round_trip(tiny_dataset):
    root, report = tiny_dataset
    ds = open_lerobot(root)
    assert ds.meta.total_episodes == TINY_EPISODES == report["episodes"]
    assert ds.meta.fps == 10
    assert set(PUSHT_FEATURES) <= set(ds.meta.features)
    assert ds.meta.features[ENV_STATE_KEY]["dtype"] == "float64"
    clips = PushTClips.open(root, clip_len=8)
    # The same episode rolled again in memory (same seed stream) equals what was written.
    seqs = np.random.SeedSequence(TINY_SEED).spawn(TINY_EPISODES)
    mix = gen.parse_mix("explore=0.4,pusher=0.45,random=0.15")
    for e in (0, TINY_EPISODES - 1):
        ep = gen.rollout((e, seqs[e], TINY_LEN, mix, True))
        got = clips.episode(e)
        np.testing.assert_array_equal(got["action"], ep["action"])
        np.testing.assert_array_equal(got["env_state"], ep["observation.environment_state"])
        np.testing.assert_array_equal(got["state"], ep["observation.state"])
        # video is lossy (AV1): decoded frames are close to the rendered ones, not equal
        diff = np.abs(got["frames"].astype(int) - ep["observation.image"].astype(int))
        assert diff.mean() < 3.0, diff.mean()
    assert 0.0 < report["contact_fraction"] <= 1.0
    assert json.loads((root / "meta" / "generation.json").read_text())["frames"] == ds.meta.total_frames


def test_states_only_dataset_holds_the_same_episodes(tiny_dataset, tmp_path):
    """--no-images writes the same states and actions as the video dataset of the same seed, without video;
    StateEpisodes reads both; the clip loader refuses it and says why."""
    from hclsm.data.states import StateEpisodes

    root, _ = tiny_dataset
    out = tmp_path / "states"
    gen.main(["--out", str(out), "--episodes", str(TINY_EPISODES), "--seed", str(TINY_SEED), "--workers", "1",
              "--episode-len", str(TINY_LEN), "--no-images"])
    assert not (out / "videos").exists()
    assert json.loads((out / "meta" / "generation.json").read_text())["images"] is False
    full, states = StateEpisodes.open(root), StateEpisodes.open(out)
    assert len(full) == len(states) == TINY_EPISODES and states.has_env_state
    for e in range(TINY_EPISODES):
        a, b = full.episode(e), states.episode(e)
        for k in ("action", "state", "env_state", "reward"):
            np.testing.assert_array_equal(a[k], b[k])
    train, val = states.split(0.5, seed=3)
    t_clip, v_clip = PushTClips.open(root, clip_len=4).split(0.5, seed=3)
    np.testing.assert_array_equal(train.episodes, t_clip.episodes)
    np.testing.assert_array_equal(val.episodes, v_clip.episodes)
    with pytest.raises(DatasetError, match="states-only dataset"):
        PushTClips.open(out)


def test_generator_is_deterministic_and_seed_dependent(tmp_path):
    a = gen.generate(tmp_path / "a", episodes=2, seed=1, episode_len=15, progress=False)
    b = gen.generate(tmp_path / "b", episodes=2, seed=1, episode_len=15, progress=False)
    gen.generate(tmp_path / "c", episodes=2, seed=2, episode_len=15, progress=False)
    assert a["frames"] == b["frames"]
    ca, cb, cc = (PushTClips.open(tmp_path / n, clip_len=4) for n in "abc")
    np.testing.assert_array_equal(ca.arrays["action"], cb.arrays["action"])
    np.testing.assert_array_equal(ca.arrays["env_state"], cb.arrays["env_state"])
    assert not np.array_equal(ca.arrays["env_state"][:1], cc.arrays["env_state"][:1])


def test_recorded_episode_replays_exactly_in_the_simulator(tiny_dataset):
    root, _ = tiny_dataset
    clips = PushTClips.open(root)
    env = ps.make_env(max_episode_steps=None)
    env.reset(seed=0)
    for e in range(TINY_EPISODES):
        ep = clips.episode(e)
        ps.restore(env, ep["env_state"][0])
        for t in range(len(ep["action"]) - 1):
            env.step(ep["action"][t])
            err = np.abs(ps.get_state(env)[:3] - ep["env_state"][t + 1][:3]).max()
            assert err < 1e-6, (e, t, err)


def test_clips_split_padding_and_normalisation(tiny_dataset):
    root, _ = tiny_dataset
    clips = PushTClips.open(root, clip_len=16)
    train, val = clips.split(val_fraction=0.34, seed=0)
    assert set(train.episodes).isdisjoint(val.episodes)
    assert len(val.episodes) == 2 and len(train.episodes) == 4
    item = train[0]
    assert item["frames"].shape == (16, 3, 96, 96) and item["frames"].dtype == torch.uint8
    assert item["actions"].shape == (16, 2) and item["mask"].all()
    assert item["actions"].abs().max() <= 1.0 + 1e-6
    batch = train.get_batch([0, 1, 2])
    assert batch["frames"].shape == (3, 16, 3, 96, 96)
    assert torch.equal(batch["actions"][1], train[1]["actions"])
    # clips longer than an episode are padded and masked
    long = clips.subset(clips.episodes, clip_len=TINY_LEN + 10)
    it = long[0]
    n = int(clips.ep_len[0])
    assert it["mask"].sum() == n and not it["mask"][n:].any()
    assert (it["actions"][n:] == 0).all()
    # normalised actions map back to the dataset's
    world = clips.normalizer.unnormalize(it["actions"][:n].double()).numpy()
    np.testing.assert_allclose(world, clips.episode(0)["action"], atol=1e-3)


def test_action_normaliser_round_trip_numpy_and_torch():
    n = ActionNormalizer((10.0, 0.0), (500.0, 512.0))
    x = np.random.default_rng(0).uniform(0, 512, (100, 2))
    np.testing.assert_allclose(n.unnormalize(n.normalize(x)), x, atol=1e-3)
    np.testing.assert_allclose(n.normalize(np.array([[10.0, 0.0], [500.0, 512.0]])), [[-1, -1], [1, 1]])
    t = torch.tensor(x)
    assert torch.allclose(n.unnormalize(n.normalize(t)), t)
    assert ActionNormalizer.from_dict(n.to_dict()) == n
    with pytest.raises(ValueError, match="empty"):
        ActionNormalizer((5.0, 5.0), (5.0, 9.0))


def test_frame_cache_is_reused_and_corruption_is_reported(tiny_dataset, tmp_path):
    root, _ = tiny_dataset
    cache = tmp_path / "cache"
    a = PushTClips.open(root, cache_dir=cache)
    b = PushTClips.open(root, cache_dir=cache)  # reused
    np.testing.assert_array_equal(np.asarray(a.frames[:5]), np.asarray(b.frames[:5]))
    data = cache / "frames.u8"
    with open(data, "r+b") as f:
        f.truncate(data.stat().st_size // 2)
    with pytest.raises(DatasetError, match="corrupt.*delete"):
        PushTClips.open(root, cache_dir=cache)
    (cache / "cache.json").write_text("{not json")
    with pytest.raises(DatasetError, match="delete"):
        PushTClips.open(root, cache_dir=cache)


def test_a_video_with_dropped_frames_is_refused(tiny_dataset, tmp_path):
    """lerobot's streaming encoder drops frames under CPU load (a warning only); the episode's video is then
    shorter than its rows and every later frame of it belongs to another step. The loader must refuse it.
    Emulated by shortening episode 2's video span in the metadata, as a drop of 2 frames leaves it."""
    import shutil

    import pyarrow.parquet as pq

    root = tmp_path / "dropped"
    shutil.copytree(tiny_dataset[0], root, ignore=shutil.ignore_patterns("hclsm_cache"))
    path = next((root / "meta" / "episodes").rglob("*.parquet"))
    table = pq.read_table(path)
    key = "videos/observation.image/to_timestamp"
    to = table.column(key).to_pylist()
    to[2] -= 0.2  # 2 frames at 10 fps
    pq.write_table(table.set_column(table.schema.get_field_index(key), key, [to]), path)
    with pytest.raises(DatasetError, match="episode 2 .* video frames for .* rows: frames were dropped"):
        PushTClips.open(root, cache_dir=tmp_path / "cache")


def test_two_trainings_building_one_frame_cache_at_once_both_succeed(tiny_dataset, tmp_path, monkeypatch):
    """Two pretrain runs started together on one dataset both build its frame cache; every rename
    waits here until both builders reach it, the interleaving that lost a run on the GPU machine."""
    import os
    import threading

    from hclsm.data import clips

    root, _ = tiny_dataset
    cache = tmp_path / "cache"
    both = threading.Barrier(2, timeout=30)
    real_replace = os.replace

    def replace_when_both_are_here(src, dst):
        both.wait()
        real_replace(src, dst)

    monkeypatch.setattr(clips.os, "replace", replace_when_both_are_here)
    opened, failed = [], []

    def open_clips():
        try:
            opened.append(PushTClips.open(root, cache_dir=cache))
        except Exception as e:  # noqa: BLE001 - reported by the assertion below
            failed.append(e)

    threads = [threading.Thread(target=open_clips) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not failed, failed
    monkeypatch.setattr(clips.os, "replace", real_replace)
    again = PushTClips.open(root, cache_dir=cache)  # the cache that landed is complete and valid
    np.testing.assert_array_equal(np.asarray(opened[0].frames), np.asarray(again.frames))
    assert sorted(p.name for p in cache.iterdir()) == ["cache.json", "frames.u8"]  # no temporary left


def test_missing_path_and_offline_hub_give_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="does not exist.*hclsm.data.generate"):
        PushTClips.open(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a LeRobot dataset"):
        PushTClips.open(tmp_path / "empty")
    with pytest.raises(DatasetError, match="local dataset"):
        PushTClips.open("lerobot/pusht")  # HF_HUB_OFFLINE=1: never reaches the hub


def _write_dataset(root, fps=10, features=None, shape=(96, 96, 3)):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = features or {k: dict(v) for k, v in PUSHT_FEATURES.items()}
    feats["observation.image"] = dict(feats.get("observation.image", PUSHT_FEATURES["observation.image"]),
                                      shape=shape)
    ds = LeRobotDataset.create("local/bad", fps=fps, features=feats, root=root, use_videos=True,
                               video_backend="pyav")
    rng = np.random.default_rng(0)
    for _ in range(3):
        frame = {}
        for k, v in feats.items():
            dtype = np.uint8 if v["dtype"] == "video" else v["dtype"]
            frame[k] = (rng.uniform(0, 255, v["shape"])).astype(dtype)
        ds.add_frame(frame | {"task": "t"})
    ds.save_episode()
    ds.finalize()


def test_datasets_with_other_fps_shape_or_names_are_rejected(tmp_path):
    _write_dataset(tmp_path / "fps", fps=20)
    with pytest.raises(DatasetError, match="fps is 20"):
        PushTClips.open(tmp_path / "fps")
    _write_dataset(tmp_path / "shape", shape=(64, 64, 3))
    with pytest.raises(DatasetError, match=r"\(64, 64, 3\)"):
        PushTClips.open(tmp_path / "shape")
    feats = {k: dict(v) for k, v in PUSHT_FEATURES.items() if k != "action"}
    feats["actions"] = dict(PUSHT_FEATURES["action"])
    _write_dataset(tmp_path / "names", features=feats)
    with pytest.raises(DatasetError, match="lacks features.*action"):
        PushTClips.open(tmp_path / "names")


def test_dataset_without_environment_state_still_loads(tmp_path):
    feats = {k: dict(v) for k, v in PUSHT_FEATURES.items() if k != ENV_STATE_KEY}
    _write_dataset(tmp_path / "nostate", features=feats)
    clips = PushTClips.open(tmp_path / "nostate", clip_len=2)
    assert not clips.has_env_state and "env_state" not in clips[0]


def test_unwritable_or_existing_output_fails_before_work(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit, match="cannot create"):
        gen.generate(blocker / "sub" / "ds", episodes=1, progress=False)
    (tmp_path / "exists").mkdir()
    with pytest.raises(SystemExit, match="--overwrite"):
        gen.generate(tmp_path / "exists", episodes=1, progress=False)
    with pytest.raises(ValueError, match="unknown policy"):
        gen.parse_mix("pusher=1,teleport=2")


def test_interrupted_generation_leaves_nothing_that_loads(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = gen.rollout

    def flaky(task):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(task)

    monkeypatch.setattr(gen, "rollout", flaky)
    with pytest.raises(KeyboardInterrupt):
        gen.generate(tmp_path / "ds", episodes=3, episode_len=10, progress=False)
    assert not (tmp_path / "ds").exists()
    assert not (tmp_path / "ds.partial").exists()
    with pytest.raises(DatasetError):
        PushTClips.open(tmp_path / "ds")


def test_played_episodes_are_recorded_as_a_states_only_dataset(tmp_path, capsys):
    """plan_pusht --record: the states-only dataset holds each P2 episode from its reset state, one row per env
    step, with the action taken from that state (restoring row t and stepping action t gives row t + 1), the
    rewards the run scored, and refuses a folder that exists."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents import plan_pusht
    from hclsm.data.states import StateEpisodes

    rec = tmp_path / "rec"
    summary = plan_pusht.main(["--agent", "random", "--episodes", "2", "--seeds", "1003", "--max-steps", "12",
                               "--no-video", "--out", str(tmp_path / "out"), "--record", str(rec)])
    data = StateEpisodes.open(rec)
    assert list(data.episodes) == [0, 1] and data.has_env_state
    results = json.loads((tmp_path / "out" / "p2_random_cem" / "results.json").read_text())["episodes"]
    env = ps.make_env(obs_type="state", max_episode_steps=None)
    for e, seed in zip(data.episodes, (1003, 1004), strict=True):
        ep = data.episode(int(e))
        assert ep["env_state"].shape == (12, 10) and ep["action"].shape == (12, 2)
        env.reset(seed=seed)
        np.testing.assert_allclose(ep["env_state"][0], ps.get_state(env), atol=1e-9)  # the reset state
        np.testing.assert_allclose(ep["reward"].sum(), results[int(e)]["sum_reward"], rtol=1e-5)
        for t in range(11):
            ps.restore(env, ep["env_state"][t])
            env.step(ep["action"][t])
            np.testing.assert_allclose(ps.get_state(env)[6:8], ep["env_state"][t + 1, 6:8], atol=1e-3)
    assert summary["episodes"] == 2
    with pytest.raises(SystemExit):
        plan_pusht.main(["--agent", "random", "--episodes", "1", "--no-video", "--out", str(tmp_path / "o2"),
                         "--record", str(rec)])
    assert "already exists" in capsys.readouterr().err


def test_p1_episodes_are_recorded_from_each_pairs_start(tiny_dataset, tmp_path):
    """plan_pusht --protocol p1 --record: one episode per pair, from the pair's start state (the dataset's frame),
    as many rows as the env steps the run counted, each row's action stepping it to the next row."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents import plan_pusht
    from hclsm.data import record
    from hclsm.eval import protocols

    data_dir, _ = tiny_dataset
    rec = tmp_path / "rec.npz"
    plan_pusht.main(["--protocol", "p1", "--agent", "random", "--episodes", "2", "--data", str(data_dir),
                     "--no-video", "--out", str(tmp_path / "out"), "--record", str(rec)])
    episodes = record.load_npz(rec)
    results = json.loads((tmp_path / "out" / "p1_random_cem" / "results.json").read_text())["episodes"]
    pairs = protocols.p1_pairs(PushTClips.open(data_dir), n=2, seed=0)
    assert len(episodes) == 2
    state_key = "observation.environment_state"  # save_npz keeps the dataset's feature names
    env = ps.make_env(obs_type="state", max_episode_steps=None)
    env.reset(seed=0)
    for ep, res, pair in zip(episodes, results, pairs, strict=True):
        assert ep[state_key].shape == (res["steps"], 10) and ep["action"].shape == (res["steps"], 2)
        ps.restore_by_replay(env, pair.first_state, pair.actions)
        np.testing.assert_allclose(ep[state_key][0], ps.get_state(env), atol=1e-9)
        for t in range(res["steps"] - 1):
            ps.restore(env, ep[state_key][t])
            env.step(ep["action"][t])
            np.testing.assert_allclose(ps.get_state(env)[6:8], ep[state_key][t + 1, 6:8], atol=1e-3)


def test_episodes_recorded_as_npz_join_into_the_same_dataset(tmp_path, capsys):
    """plan_pusht --record FILE.npz (for a machine without lerobot's writer) keeps the arrays that --record DIR
    writes; `python -m hclsm.data.record` joins such files into one dataset, episodes in file order, and refuses
    a file that is not one."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from agents import plan_pusht
    from hclsm.data import record
    from hclsm.data.states import StateEpisodes

    for name, seed in (("a", 1003), ("b", 1005)):
        plan_pusht.main(["--agent", "random", "--episodes", "1", "--seeds", str(seed), "--max-steps", "8",
                         "--no-video", "--out", str(tmp_path / f"out_{name}"), "--record", str(tmp_path / f"{name}.npz")])
    assert not list(tmp_path.glob("*.partial*"))
    record.main([str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--out", str(tmp_path / "joined")])
    data = StateEpisodes.open(tmp_path / "joined")
    assert list(data.episodes) == [0, 1]
    env = ps.make_env(obs_type="state", max_episode_steps=None)
    for e, seed in zip(data.episodes, (1003, 1005), strict=True):
        ep = data.episode(int(e))
        assert ep["env_state"].shape == (8, 10)
        env.reset(seed=seed)
        np.testing.assert_allclose(ep["env_state"][0], ps.get_state(env), atol=1e-9)
    np.testing.assert_array_equal(record.load_npz(tmp_path / "b.npz")[0]["action"], data.episode(1)["action"])
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    for bad, msg in (("other.npz", "not an episode file"), ("missing.npz", "no such file")):
        with pytest.raises(SystemExit, match=msg):
            record.main([str(tmp_path / bad), "--out", str(tmp_path / "bad")])
        assert not (tmp_path / "bad").exists()


def test_finepush_episodes_start_near_the_goal_and_push_the_block_a_little(tmp_path):
    """`--policy-mix finepush=1`: each episode starts with the T near the goal and the agent clear of it, holds each
    target BLOCK_STEPS steps, and moves the block by a few px per block, as the P2 planner does near the goal."""
    from hclsm.data.policies import BLOCK_STEPS, Policy
    from hclsm.data.states import StateEpisodes
    from hclsm.geometry import GOAL_POSE, tee_distance, to_block_frame

    gen.generate(tmp_path / "fp", episodes=6, seed=3, episode_len=30, images=False, policy_mix="finepush=1",
                 progress=False)
    eps = StateEpisodes.open(tmp_path / "fp")
    moved = []
    for e in eps.episodes:
        ep = eps.episode(int(e))
        s0 = ep["env_state"][0]
        assert np.linalg.norm(s0[:2] - GOAL_POSE[:2]) < 100, s0
        local = to_block_frame(torch.as_tensor(s0[:3]), torch.as_tensor(s0[6:8])[None])
        assert float(tee_distance(local)[0]) > 15.0  # the agent's disc starts outside the T
        a = ep["action"]
        assert all(np.array_equal(a[t], a[t - 1]) for t in range(1, len(a)) if t % BLOCK_STEPS), a[:10]
        b = ep["env_state"][:, :2]
        moved += list(np.linalg.norm(b[BLOCK_STEPS::BLOCK_STEPS] - b[:-BLOCK_STEPS:BLOCK_STEPS], axis=1))
    assert 0 < np.mean(moved) < 10, moved
    p = Policy("finepush", 0.0, np.random.default_rng(0))
    far = p.start_state(np.zeros(10))
    assert far[3:6].tolist() == [0, 0, 0] and far[8:].tolist() == [0, 0]
    assert Policy("pusher", 0.0, np.random.default_rng(0)).start_state(np.arange(10.0)).tolist() == list(range(10))


def test_wallpush_episodes_start_near_a_wall_and_push_toward_it(tmp_path):
    """`--policy-mix wallpush=1`: each episode starts with the T at rest 2-60 px from a wall (its nearest corner) and
    through none, the agent outside it on the side away from that wall; targets are held BLOCK_STEPS steps, and most
    blocks move the target toward the wall nearest the T."""
    from hclsm.data.policies import BLOCK_STEPS, Policy, nearest_wall_normal
    from hclsm.data.states import StateEpisodes
    from hclsm.geometry import WALL_HIGH, WALL_LOW, tee_distance, to_block_frame
    from hclsm.world_model.block_dynamics import wall_clearance

    gen.generate(tmp_path / "wp", episodes=6, seed=3, episode_len=20, images=False, policy_mix="wallpush=1",
                 progress=False)
    eps = StateEpisodes.open(tmp_path / "wp")
    for e in eps.episodes:
        ep = eps.episode(int(e))
        s0 = np.array(ep["env_state"][0])
        assert 1.5 < float(wall_clearance(torch.as_tensor(s0[:3]))) < 60.5, s0
        local = to_block_frame(torch.as_tensor(s0[:3]), torch.as_tensor(s0[6:8])[None])
        assert float(tee_distance(local)[0]) > 15.0
        assert (nearest_wall_normal(s0[:2]) @ (s0[6:8] - s0[:2])) < 0  # the agent on the far side
        a = ep["action"]
        assert all(np.array_equal(a[t], a[t - 1]) for t in range(1, len(a)) if t % BLOCK_STEPS), a[:10]
    assert nearest_wall_normal(np.array([WALL_LOW + 3, 200.0])).tolist() == [-1, 0]
    assert nearest_wall_normal(np.array([250.0, WALL_HIGH - 3])).tolist() == [0, 1]
    # the T near the top wall (y = 60), the agent beside it: wallpush's first blocks mostly move up, toward the wall,
    # where "blocks" (aimed at the T) goes up as often as down
    state = np.array([250.0, 60.0, 0.3, 0, 0, 0, 350.0, 60.0, 0, 0])
    up = {kind: np.mean([Policy(kind, 0.0, np.random.default_rng(i))(state)[1] < 60.0 for i in range(300)])
          for kind in ("wallpush", "blocks")}
    assert up["wallpush"] > 0.7 and abs(up["blocks"] - 0.5) < 0.1, up


def test_offtable_episodes_start_with_the_tee_partly_out_of_view_and_the_agent_clear_of_it(tmp_path):
    """`--policy-mix offtable=1` (state-reader data): each episode starts with 30-95% of the T's area in view, at
    rest, the agent on the table 40-110 px from it and clear of it."""
    from hclsm.data.states import StateEpisodes
    from hclsm.geometry import tee_distance, tee_in_view, to_block_frame

    gen.generate(tmp_path / "off", episodes=6, seed=3, episode_len=5, images=False, policy_mix="offtable=1",
                 progress=False)
    eps = StateEpisodes.open(tmp_path / "off")
    for e in eps.episodes:
        s0 = np.array(eps.episode(int(e))["env_state"][0])
        assert 0.3 <= tee_in_view(s0[:3]) <= 0.95 and s0[3:6].tolist() == [0, 0, 0], s0
        assert (s0[6:8] > 15).all() and (s0[6:8] < 497).all() and 40 <= np.linalg.norm(s0[6:8] - s0[:2]) <= 110, s0
        assert float(tee_distance(to_block_frame(torch.as_tensor(s0[:3]), torch.as_tensor(s0[6:8])[None]))[0]) > 15


def test_npz_episodes_match_the_dataset_folder_and_train(tiny_dataset, tmp_path):
    """`generate --out X.npz` (no lerobot): the same episodes as the dataset folder for the same seed (states and
    actions exactly; frames within the folder's video coding), read by PushTClips.open into the same clips and
    normaliser, and trained on by the Trainer; a file without frames, or no file, is a DatasetError naming it."""
    from hclsm.config import HCLSMConfig
    from hclsm.training.trainer import Trainer

    root, report = tiny_dataset
    out = tmp_path / "tiny.npz"
    gen.main(["--out", str(out), "--episodes", str(TINY_EPISODES), "--seed", str(TINY_SEED), "--workers", "1",
              "--episode-len", str(TINY_LEN)])
    assert json.loads(out.with_suffix(".json").read_text())["frames"] == report["frames"]
    with pytest.raises(SystemExit, match="already exists"):  # nothing replaced without --overwrite
        gen.main(["--out", str(out), "--episodes", "1"])
    a, b = PushTClips.open(root, clip_len=4), PushTClips.open(out, clip_len=4)
    for k in ("action", "state", "reward", "env_state", "ep_from", "ep_len"):
        np.testing.assert_array_equal(a.arrays[k], b.arrays[k], err_msg=k)
    assert a.normalizer.to_dict() == b.normalizer.to_dict()
    fa, fb = a.get_batch([0, 5]), b.get_batch([0, 5])
    assert fa["frames"].shape == fb["frames"].shape and torch.equal(fa["actions"], fb["actions"])
    assert (fa["frames"].float() - fb["frames"].float()).abs().mean() < 3.0  # the folder's frames went through AV1
    cfg = HCLSMConfig.preset("tiny", batch_size=2, clip_len=4)
    train, val = b.split(0.34, seed=0)
    row = Trainer(cfg, train, val, tmp_path / "run", steps=2, val_every=100, ckpt_every=100,
                  progress=False).train_step()
    assert np.isfinite(row["total"])
    gen.generate(tmp_path / "states.npz", episodes=1, episode_len=5, images=False, progress=False)
    for bad, msg in ((tmp_path / "states.npz", "lacks.*observation.image.*without --no-images"),
                     (tmp_path / "none.npz", "no such file")):
        with pytest.raises(DatasetError, match=msg):
            PushTClips.open(bad)
