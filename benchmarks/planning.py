"""Replanning latency of CEM on the model, and dream-env throughput, beside gym_pusht's own pixel env.

    python benchmarks/planning.py [--checkpoint PATH] [--device cpu|cuda] [--vector-envs 1024]

In one run: (1) one CEM replan at the P1 planner size (300 samples x 30 iterations, horizon 5
blocks x frameskip 5 = 25 model steps), mean and p95 of --repeats; (2) steps/s of the single
dream env with pixel observations, drawn by the fast frame decoder (the default with the shipped model) and by
the model's broadcast decoder, with `compile=True` and with `compile="aoti"`, vs gym_pusht's pixel env (same
process, random actions, 5 untimed steps first: the compiled envs compile or load in their first), the envs taking
turns for --rounds rounds, each reporting its median;
(3) steps/s of the vectorised dream env with latent observations.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gymnasium as gym  # noqa: E402
from common import write_result  # noqa: E402

import hclsm  # noqa: E402,F401
from hclsm.envs import pusht_sim  # noqa: E402
from hclsm.planners import CEM, PlannerConfig  # noqa: E402
from hclsm.planners.costs import TaskCost  # noqa: E402
from hclsm.planners.mpc import WorldModelMPC  # noqa: E402
from hclsm.training.checkpoint import load_model  # noqa: E402


def replan_latency(model, device, repeats: int, sizes: dict, cuda_graph: bool | None = None,
                   compile_step: bool = False) -> list[float]:
    """Seconds of WorldModelMPC's replan (observe + CEM over imagine), timed by the agent itself."""
    obs = pusht_sim.make_env().reset(seed=0)[0]
    mpc = WorldModelMPC(model, CEM(PlannerConfig(**sizes), device=device), lambda state: TaskCost(model),
                        device=device, cuda_graph=cuda_graph, compile_step=compile_step)
    out = []
    for _ in range(repeats + 1):
        mpc.reset()  # empty action queue and history: every act() replans from the same frame
        mpc.act(obs)
        out.append(mpc.latencies[-1])
    return out[1:]  # the first includes one-time allocation, compilation, and on a GPU the graph recording


def env_rate(env, steps: int, warmup: int = 5) -> float:
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(warmup):
        env.step(rng.uniform(50, 450, 2).astype(np.float32))
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(50, 450, 2).astype(np.float32))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--env-steps", type=int, default=300)
    p.add_argument("--vector-envs", type=int, default=256)
    p.add_argument("--compare-frame-decoder", default=None, metavar="FILE",
                   help="also time the AOTInductor env drawing with this frame decoder file (e.g. an earlier "
                        "checkpoints/frame_decoder.pt, `git show REV:checkpoints/frame_decoder.pt > FILE`)")
    p.add_argument("--rounds", type=int, default=3,
                   help="the pixel envs take turns for this many rounds of --env-steps each; each reports its median")
    p.add_argument("--compile", action="store_true",
                   help="also time the replan with the compiled model step (WorldModelMPC(compile_step=True))")
    p.add_argument("--env-only", action="store_true", help="skip the replan timings (part 1)")
    p.add_argument("--aoti", action=argparse.BooleanOptionalAction, default=None,
                   help="also time the env with compile=\"aoti\" (default: on a CPU only; its first build takes about 3 "
                        "minutes there, then it loads from the cache)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if args.rounds < 1 or args.env_steps < 1:
        p.error(f"--rounds and --env-steps must be >= 1, got {args.rounds} and {args.env_steps}")
    device = torch.device(args.device)
    model = load_model(args.checkpoint, device)
    sizes = dict(samples=300, iterations=30, elites=30, horizon=5, frameskip=5)
    replan = not args.env_only
    lat = np.array(replan_latency(model, device, args.repeats, sizes)) if replan else None  # CUDA graphs on a GPU
    eager = np.array(replan_latency(model, device, args.repeats, sizes, False)) if replan and device.type == "cuda" \
        else None
    comp = np.array(replan_latency(model, device, args.repeats, sizes, compile_step=True)) if replan and args.compile \
        else None
    pixel_envs = {"gym_pusht": pusht_sim.make_env(),
                  "dream": gym.make("HCLSM-Dream-PushT", checkpoint=args.checkpoint, device=device)}
    decoder = pixel_envs["dream"].unwrapped.core.pixel_decoder  # "frame" where a frame decoder belongs to this model
    if decoder == "frame":
        pixel_envs["broadcast"] = gym.make("HCLSM-Dream-PushT", checkpoint=args.checkpoint, device=device,
                                           pixel_decoder="slots")
    pixel_envs["compiled"] = gym.make("HCLSM-Dream-PushT", checkpoint=args.checkpoint, device=device, compile=True)
    aoti = device.type == "cpu" if args.aoti is None else args.aoti
    if aoti:
        pixel_envs["aoti"] = gym.make("HCLSM-Dream-PushT", checkpoint=args.checkpoint, device=device, compile="aoti")
    other = "aoti_other_decoder" if aoti else "compiled_other_decoder"  # the fastest env, drawing with another file
    if args.compare_frame_decoder:
        pixel_envs[other] = gym.make("HCLSM-Dream-PushT", checkpoint=args.checkpoint, device=device,
                                     compile="aoti" if aoti else True, frame_decoder=args.compare_frame_decoder)
    # the envs take turns, round after round, and each reports its median round: this machine's speed drifts by
    # up to 2x within minutes (gym_pusht 342-661 steps/s in one session), which one pass each would mistake for a
    # difference between the envs
    rounds = {k: [] for k in pixel_envs}
    for _ in range(args.rounds):
        for k, env in pixel_envs.items():
            rounds[k].append(env_rate(env, args.env_steps))
    median = {k: float(np.median(v)) for k, v in rounds.items()}
    sim, dream, dream_compiled, dream_aoti = (median.get(k) for k in ("gym_pusht", "dream", "compiled", "aoti"))
    broadcast = median["broadcast"] if decoder == "frame" else dream
    venv = gym.make_vec("HCLSM-Dream-PushT", num_envs=args.vector_envs, vectorization_mode="vector_entry_point",
                        checkpoint=args.checkpoint, obs_type="latent", device=device)
    venv.reset(seed=0)
    n = max(10, args.env_steps // 10)
    t0 = time.perf_counter()
    for _ in range(n):
        venv.step(np.random.uniform(50, 450, (args.vector_envs, 2)).astype(np.float32))
    vec = n * args.vector_envs / (time.perf_counter() - t0)
    res = {"preset": model.cfg.preset_name, "threads": torch.get_num_threads(),
           "replan_s": None if lat is None else lat.tolist(), "replan_mean_s": None if lat is None else float(lat.mean()),
           "replan_p95_s": None if lat is None else float(np.percentile(lat, 95)), "cuda_graph": device.type == "cuda",
           "replan_eager_mean_s": None if eager is None else float(eager.mean()),
           "replan_compiled_mean_s": None if comp is None else float(comp.mean()), "planner": sizes,
           "gym_pusht_pixels_steps_per_s": sim,
           "dream_pixels_steps_per_s": dream, "dream_pixel_decoder": decoder,
           "dream_pixels_broadcast_decoder_steps_per_s": broadcast, "dream_pixels_compiled_steps_per_s": dream_compiled,
           "dream_pixels_aoti_steps_per_s": dream_aoti,
           "dream_vector_latent_steps_per_s": vec, "vector_envs": args.vector_envs,
           "pixel_env_rounds_steps_per_s": rounds, "env_steps_per_round": args.env_steps,
           "compare_frame_decoder": args.compare_frame_decoder}
    md = "\n".join([
        f"| measurement ({model.cfg.preset_name} preset, {torch.get_num_threads()} torch threads) | value |", "|---|---|",
        *([f"| CEM replan, 300 x 30, horizon 5 x frameskip 5 | mean {lat.mean() * 1000:.0f} ms, p95 "
           f"{np.percentile(lat, 95) * 1000:.0f} ms{' (CUDA graphs)' if device.type == 'cuda' else ''} |"]
          if lat is not None else []),
        *([f"| same, kernels launched one by one (no CUDA graph) | mean {eager.mean() * 1000:.0f} ms |"]
          if eager is not None else []),
        *([f"| same, compiled model step (torch.compile){' + CUDA graphs' if device.type == 'cuda' else ''} | "
           f"mean {comp.mean() * 1000:.0f} ms |"] if comp is not None else []),
        f"| gym_pusht pixel env, 1 process (median of {args.rounds} rounds, taking turns with the dream envs) | "
        f"{sim:.0f} steps/s |",
        f"| HCLSM-Dream-PushT, pixels ({decoder} decoder, the default), single env | {dream:.0f} steps/s |",
        *([f"| same, pixels by the broadcast decoder (`pixel_decoder=\"slots\"`) | {broadcast:.0f} steps/s |"]
          if decoder == "frame" else []),
        f"| same, `compile=True` ({decoder} decoder) | {dream_compiled:.0f} steps/s |",
        *([f"| same, `compile=\"aoti\"` (AOTInductor packages, {decoder} decoder) | {dream_aoti:.0f} steps/s |"]
          if aoti else []),
        *([f"| same, `compile={'\"aoti\"' if aoti else 'True'}`, frame decoder `{args.compare_frame_decoder}` | "
           f"{median[other]:.0f} steps/s |"]
          if args.compare_frame_decoder else []),
        f"| HCLSM-Dream-PushT, latent, {args.vector_envs} envs vectorised | {vec:.0f} steps/s |"])
    write_result(f"planning_{device.type}", res, md, args.out)


if __name__ == "__main__":
    main()
