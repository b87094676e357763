"""Data-parallel training through torch.distributed (gloo, 2 CPU processes) equals one process."""

import os

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from hclsm.config import HCLSMConfig

CFG = HCLSMConfig.preset("tiny", stage1_fraction=1.0, warmup=1, batch_size=4)
STEPS = 2


def _trainer(root, out, **kw):
    from hclsm.data.clips import PushTClips
    from hclsm.training.trainer import Trainer

    train, val = PushTClips.open(root, clip_len=CFG.clip_len).split(0.34, seed=0)
    return Trainer(CFG, train, val, out, steps=STEPS, val_every=100, ckpt_every=100, progress=False, **kw)


def _worker(rank, world, root, out, port):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        tr = _trainer(root, out, shard="batch")
        tr.fit()
        torch.save(tr.model.state_dict(), os.path.join(out, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


def _params(sd):
    return torch.cat([v.float().flatten() for k, v in sd.items() if v.is_floating_point()])


def test_two_gloo_processes_with_half_batches_equal_one_process(tiny_dataset, tmp_path):
    root = tiny_dataset[0]
    one = _trainer(root, tmp_path / "one")
    one.fit()
    p1 = _params(one.model.state_dict())
    out = tmp_path / "two"
    out.mkdir()
    mp.spawn(_worker, args=(2, str(root), str(out), 29517), nprocs=2, join=True)
    r0, r1 = (torch.load(out / f"rank{r}.pt") for r in (0, 1))
    p2 = _params(r0)
    assert torch.equal(p2, _params(r1)), "ranks diverged: gradients were not synchronised"
    # the same steps on only half of each batch land elsewhere: the test can tell the difference
    half = _trainer(root, tmp_path / "half")
    half.cfg = CFG.replace(batch_size=2)
    half.fit()
    ph = _params(half.model.state_dict())
    err, gap = (p2 - p1).abs().max().item(), (ph - p1).abs().max().item()
    assert err < 1e-4 and gap > 20 * err, (err, gap)  # Adam turns float-rounding noise into ~1e-5
    assert (out / "last.pt").exists()  # written by rank 0 only
