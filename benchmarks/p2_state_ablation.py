"""Which of the planner's state models keeps P2 (or P1) from being solved? Swap one for the simulator's truth.

The default hclsm agent (agents/plan_pusht.py) reads the present block pose with the state reader and rolls
the block with the learned block dynamics along the agent dynamics' path. This runs the same agent, the
same planner, on P2 seeds with:

    --true-reading   the present block pose (block_now) from the simulator instead of the reader
    --true-blocks    the block rolled by exact simulator copies under the planned actions instead of the
                     block dynamics (each candidate restored from the real env's state, as oracle-cem does)

Both at once leave only the agent dynamics and the planner: the gap from there to oracle-cem (5/5 at the
CPU default size, 16 x 3, horizon 5) is the relative-step parametrisation and the oracle's commit.

    python benchmarks/p2_state_ablation.py --true-reading --episodes 5 --seeds 1000 --out runs/abl_read
    python benchmarks/p2_state_ablation.py --true-blocks -- --samples 16   # after --, plan_pusht's options

Writes plan_pusht's results.json / coverage.png under --out (GIFs off). With `--pairs FILE` (an export of
benchmarks/p1_exported_pairs.py) it runs P1's pairs instead and writes that script's JSON to --out (a .json
file); --true-reading then also reads the goal image as the goal state itself:

    python benchmarks/p2_state_ablation.py --true-reading --pairs p1_pairs_val20.npz --out runs/p1_read.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents import plan_pusht  # noqa: E402
from benchmarks.common import WatchedAgent, run_p2_wrapped  # noqa: E402
from hclsm.envs import pusht_sim  # noqa: E402


class SimBlockPath:
    """A `block_path` (hclsm.planners.costs) from exact simulator copies: agent path (K, H, 2) px (unused: the
    simulator moves its own agent) and actions (K, H, 2) px -> (K, H, 3) px block poses from `start` (10,)."""

    def __init__(self, sim, start: np.ndarray):
        self.sim, self.start = sim, start

    def __call__(self, path: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        acts = actions.detach().cpu().numpy().astype(np.float32)
        out = np.empty(acts.shape[:2] + (3,))
        for k in range(acts.shape[0]):
            pusht_sim.restore(self.sim, self.start)
            for t in range(acts.shape[1]):
                self.sim.step(acts[k, t])
                out[k, t] = pusht_sim.get_state(self.sim)[:3]
        return torch.as_tensor(out, dtype=actions.dtype, device=actions.device)


class TrueReader:
    """A stand-in for the state reader whose `read` returns the simulator's present agent xy and block pose."""

    def __init__(self):
        self.state: np.ndarray | None = None

    def read(self, frames: torch.Tensor):
        s = torch.as_tensor(self.state, dtype=torch.float32, device=frames.device)
        return s[None, 6:8], s[None, :3]


class AblatedAgent(WatchedAgent):
    """Wraps a plan_pusht ModelAgent: its costs take the block's present pose and / or its imagined path from the
    real env's state before each action."""

    def __init__(self, agent, true_reading: bool, true_blocks: bool):
        super().__init__(agent)
        if true_reading:
            agent.reader = TrueReader()
        if true_blocks:
            self.sim = pusht_sim.make_env(obs_type="state", max_episode_steps=None)
            self.sim.reset(seed=0)

            def exact_blocks(cost):
                cost.block_path = SimBlockPath(self.sim, self.state)
                return cost

            self.watch_costs(exact_blocks)

    def before_reset(self) -> None:
        if isinstance(self.agent.reader, TrueReader) and self.goal_state is not None:
            self.agent.reader.state = self.goal_state  # P1: the goal image is read as the goal state

    def before_act(self) -> None:
        if isinstance(self.agent.reader, TrueReader):
            self.agent.reader.state = self.state


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--true-reading", action="store_true")
    p.add_argument("--true-blocks", action="store_true")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seeds", type=int, default=1000)
    p.add_argument("--out", default="out/p2_state_ablation", help="a folder (P2) or a .json file (P1, --pairs)")
    p.add_argument("--pairs", default=None, metavar="FILE",
                   help="P1 instead of P2: the pairs benchmarks/p1_exported_pairs.py exported (--episodes, "
                        "--seeds unused; --first, --skip pick pairs)")
    p.add_argument("--first", type=int, default=None, help="P1: only N pairs (from --skip on)")
    p.add_argument("--skip", type=int, default=0, help="P1: leave out the first N pairs")
    p.add_argument("rest", nargs="*", help="after --: more agents/plan_pusht.py options")
    args = p.parse_args(argv)
    if not (args.true_reading or args.true_blocks):
        p.error("pass --true-reading and/or --true-blocks (without either this is plain agents/plan_pusht.py)")

    def ablated(agent):
        if not isinstance(agent, plan_pusht.ModelAgent) or agent.block_dynamics is None:
            raise SystemExit("error: the ablation swaps parts of the default hclsm agent with block dynamics; "
                             "leave --agent, --reader, --agent-dynamics and --block-dynamics at their defaults")
        return AblatedAgent(agent, args.true_reading, args.true_blocks)

    if args.pairs is not None:
        from benchmarks import p1_exported_pairs

        if not Path(args.pairs).is_file():
            p.error(f"--pairs {args.pairs}: no such file (write it with benchmarks/p1_exported_pairs.py export)")
        if not args.out.endswith(".json"):
            p.error(f"--out {args.out!r}: with --pairs, name the results file (ending in .json)")
        return p1_exported_pairs.run(args.pairs, args.out, args.first, ["--device", "cpu", "--no-video", *args.rest],
                                     args.skip, wrap=ablated)
    return run_p2_wrapped(ablated, args.episodes, args.seeds, args.out, args.rest)


if __name__ == "__main__":
    main()
