import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# `make test` runs the suite in pytest-xdist workers, one per core: each computes with one thread (set before
# torch is imported), since two workers of two threads each on CI's two cores run slower than one.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402

TINY_EPISODES, TINY_LEN, TINY_SEED = 6, 40, 7


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 6-episode, <=40-step dataset from the real generator (written once per test session)."""
    from hclsm.data.generate import generate

    out = tmp_path_factory.mktemp("data") / "pusht_tiny"
    report = generate(out, episodes=TINY_EPISODES, seed=TINY_SEED, workers=1, episode_len=TINY_LEN, progress=False)
    return out, report


@pytest.fixture(scope="session")
def tiny_run(tiny_dataset, tmp_path_factory):
    """The tiny preset trained for 45 CPU steps on the tiny dataset: (validation before, TrainResult).

    45 steps, not 90: held-out reconstruction and prediction stand at 0.16x their first values after 30 steps and
    stay there to 90 (2026-12-19). Still the suite's most expensive fixture (about 1 min): its tests carry
    `pytest.mark.xdist_group("tiny_run")`, so that `make test`'s workers (`--dist loadgroup`) train it once."""
    from hclsm.config import HCLSMConfig
    from hclsm.data.clips import PushTClips
    from hclsm.training.trainer import Trainer

    cfg = HCLSMConfig.preset("tiny")
    train, val = PushTClips.open(tiny_dataset[0], clip_len=cfg.clip_len).split(0.34, seed=0)
    tr = Trainer(cfg, train, val, tmp_path_factory.mktemp("runs") / "tiny", steps=45, val_every=15, ckpt_every=45,
                 progress=False)
    before = tr.validate()
    return before, tr.fit(), train


@pytest.fixture(scope="session")
def dream_checkpoint(tmp_path_factory):
    """An untrained tiny model saved as a checkpoint: the env's plumbing does not need a good model."""
    import torch

    from hclsm.config import HCLSMConfig
    from hclsm.data.normalize import ActionNormalizer
    from hclsm.training.checkpoint import FORMAT, save_atomic
    from hclsm.world_model.model import HCLSM

    torch.manual_seed(0)
    cfg = HCLSMConfig.preset("tiny")
    m = HCLSM(cfg)
    path = tmp_path_factory.mktemp("ck") / "tiny.pt"
    save_atomic({"format": FORMAT, "config": cfg.to_dict(), "normalizer": ActionNormalizer.world().to_dict(),
                 "model": m.state_dict()}, path)
    return path


@pytest.fixture
def two_block_fits():
    """Two untrained block-dynamics fits whose last layers are scaled up so that they disagree: an ensemble to
    score plans with (hclsm.world_model.block_dynamics.EnsemblePath)."""
    import torch

    from hclsm.world_model.block_dynamics import BlockDynamics, BlockDynamicsConfig

    members = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        dyn = BlockDynamics(BlockDynamicsConfig(hidden=16, layers=1))
        torch.nn.init.normal_(dyn.mlp[-1].weight, std=0.3)
        members.append(dyn)
    return members
