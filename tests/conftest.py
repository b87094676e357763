import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest  # noqa: E402

TINY_EPISODES, TINY_LEN, TINY_SEED = 6, 40, 7


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 6-episode, <=40-step dataset from the real generator (written once per test session)."""
    from hclsm.data.generate import generate

    out = tmp_path_factory.mktemp("data") / "pusht_tiny"
    report = generate(out, episodes=TINY_EPISODES, seed=TINY_SEED, workers=1, episode_len=TINY_LEN, progress=False)
    return out, report
