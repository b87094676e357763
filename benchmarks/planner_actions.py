"""How wrong is the model on the actions a planner tries? Heads on imagined states vs the simulator.

    python benchmarks/planner_actions.py --data data/val20 [--checkpoint PATH] [--starts 30] [--samples 8]

From held-out (episode, frame) starts, restored exactly in gym_pusht (`restore_by_replay`), the model
observes the 3-frame context and imagines 25 steps (5 blocks of 5, the planners' default) under
three kinds of action sequence, which the simulator then runs from the same state:
- `data`: the episode's recorded actions (what the model was trained on);
- `absolute`: CEM's first-iteration samples, targets anywhere on the table (N(0, 0.5) in normalised
  units, clamped), what `agents/plan_pusht.py` plans with by default;
- `relative`: the same samples as moves of at most `--step` px per block from the last executed
  action (`WorldModelMPC(relative_step_px=...)`, `hclsm.planners.mpc.chain_blocks`).
For each, the agent-head and block-pose-head errors (px) at the last context frame and after 5 and 25
steps, beside copy-last (how far the truth moved). A model that is accurate on `data` and far off on
`absolute` is being asked about actions it never saw.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from hclsm.data.clips import PushTClips  # noqa: E402
from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.planners.mpc import chain_blocks, normalised_step  # noqa: E402
from hclsm.training.checkpoint import load_model  # noqa: E402

CONTEXT, BLOCKS, FRAMESKIP = 3, 5, 5
SOURCES = ("data", "absolute", "relative")
CHECK = (0, 5, 25)  # steps after the last context frame


def action_sets(model, ep: dict, s: int, K: int, step_px: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Normalised (K, 25, 2) action sequences of each source from frame s (the last context frame)."""
    norm = model.normalizer
    H = BLOCKS * FRAMESKIP
    data = norm.normalize(ep["action"][s:s + H].astype(np.float64))[None].repeat(K, 0)
    blocks = torch.from_numpy(rng.normal(0.0, 0.5, (K, BLOCKS, 2))).float().clamp(-1.0, 1.0)
    anchor = torch.from_numpy(norm.normalize(ep["action"][s - 1].astype(np.float64))).float()
    rel = chain_blocks(blocks, anchor, normalised_step(norm, step_px))
    return {"data": data.astype(np.float32),
            "absolute": blocks.repeat_interleave(FRAMESKIP, 1).numpy(),
            "relative": rel.repeat_interleave(FRAMESKIP, 1).numpy()}


@torch.no_grad()
def evaluate(model, clips, starts: int, K: int, step_px: float, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    H = BLOCKS * FRAMESKIP
    cands = [(int(e), s) for e in clips.episodes for s in range(CONTEXT - 1, int(clips.ep_len[e]) - H)]
    picks = [cands[i] for i in rng.choice(len(cands), min(starts, len(cands)), replace=False)]
    env = pusht_sim.make_env(obs_type="pixels_agent_pos", max_episode_steps=None)
    env.reset(seed=0)
    dev = next(model.parameters()).device
    err = {src: {k: {h: [] for h in CHECK} for k in ("agent", "block", "agent_copy", "block_copy")} for src in SOURCES}
    for e, s in picks:
        ep = clips.episode(e)
        f = torch.from_numpy(ep["frames"][s - CONTEXT + 1:s + 1]).permute(0, 3, 1, 2)[None].to(dev)
        a_ctx = model.normalizer.normalize(torch.from_numpy(ep["action"][s - CONTEXT + 1:s]).double()).float()[None]
        st = model.observe(f, a_ctx.to(dev))
        for src, acts in action_sets(model, ep, s, K, step_px, rng).items():
            traj = model.imagine(st.index(torch.zeros(K, dtype=torch.long, device=dev)), torch.from_numpy(acts).to(dev))
            agent = torch.cat([model.agent_position(st).expand(K, 2)[:, None], model.agent_position(traj)], 1)
            agent = model.normalizer.unnormalize(agent.double()).cpu().numpy()  # (K, 1 + H, 2) px
            pose = torch.cat([model.block_pose(st).expand(K, 4)[:, None], model.block_pose(traj)], 1)
            block = ((pose[..., :2] + 1.0) * 256.0).double().cpu().numpy()  # (K, 1 + H, 2) px
            world = model.normalizer.unnormalize(acts.astype(np.float64)).clip(0.0, 512.0).astype(np.float32)
            for k in range(K):
                pusht_sim.restore_by_replay(env, ep["env_state"][0], ep["action"][:s])
                true = [pusht_sim.get_state(env)]
                for a in world[k]:
                    env.step(a)
                    true.append(pusht_sim.get_state(env))
                for h in CHECK:
                    err[src]["agent"][h].append(np.linalg.norm(agent[k, h] - true[h][6:8]))
                    err[src]["block"][h].append(np.linalg.norm(block[k, h] - true[h][:2]))
                    err[src]["agent_copy"][h].append(np.linalg.norm(true[0][6:8] - true[h][6:8]))
                    err[src]["block_copy"][h].append(np.linalg.norm(true[0][:2] - true[h][:2]))
    return {src: {k: {str(h): float(np.mean(v)) for h, v in d.items()} for k, d in r.items()}
            for src, r in err.items()} | {"starts": len(picks), "samples": K, "step_px": step_px}


def markdown(r: dict) -> str:
    rows = [f"| {src} | " + " | ".join(f"{r[src][k]['5']:.0f} / {r[src][k]['25']:.0f}"
                                       for k in ("agent", "agent_copy", "block", "block_copy"))
            + f" | {r[src]['agent']['0']:.0f} / {r[src]['block']['0']:.0f} |" for src in SOURCES]
    return "\n".join([
        f"Head errors on imagined states vs gym_pusht (px, after 5 / 25 steps; {r['starts']} val starts x "
        f"{r['samples']} sequences; relative: at most {r['step_px']:.0f} px per block)", "",
        "| actions | agent head | agent moved (copy-last) | block head | block moved (copy-last) | at 0 steps (agent / block) |",
        "|---|---|---|---|---|---|", *rows])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="held-out dataset with observation.environment_state")
    p.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    p.add_argument("--starts", type=int, default=30)
    p.add_argument("--samples", type=int, default=8, help="action sequences per start and source")
    p.add_argument("--step", type=float, default=40.0, help="relative: px per block")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if args.starts < 1 or args.samples < 1 or not args.step > 0:
        raise SystemExit(f"error: --starts and --samples must be >= 1 and --step > 0, got {args.starts}, "
                         f"{args.samples}, {args.step}")
    clips = PushTClips.open(args.data)
    if not clips.has_env_state:
        raise SystemExit(f"error: {args.data} has no observation.environment_state; make one with "
                         "`python -m hclsm.data.generate`")
    model = load_model(args.checkpoint, "cpu")
    r = evaluate(model, clips, args.starts, args.samples, args.step) | {"checkpoint": args.checkpoint or "shipped"}
    write_result("planner_actions", r, markdown(r), args.out)


if __name__ == "__main__":
    main()
