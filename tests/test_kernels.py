"""hclsm.kernels.ssm_scan: the fast paths equal the sequential reference (float64), gradients included."""

from pathlib import Path

import pytest
import torch

from hclsm.kernels import (
    selective_scan,
    selective_scan_ref,
    selective_state_update,
    selective_state_update_ref,
)


def _inputs(n=3, T=7, D=5, S=4, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, T, D, generator=g, dtype=dtype)
    dt = torch.nn.functional.softplus(torch.randn(n, T, D, generator=g, dtype=dtype))
    A = -torch.rand(D, S, generator=g, dtype=dtype) * 3 - 0.1
    B = torch.randn(n, T, S, generator=g, dtype=dtype)
    C = torch.randn(n, T, S, generator=g, dtype=dtype)
    Dv = torch.randn(D, generator=g, dtype=dtype)
    h0 = torch.randn(n, D, S, generator=g, dtype=dtype)
    return x, dt, A, B, C, Dv, h0


@pytest.mark.parametrize("shape", [(3, 7, 5, 4), (2, 1, 3, 1), (4, 16, 6, 8), (1, 33, 2, 3)])
def test_scan_matches_reference_including_last_state(shape):
    n, T, D, S = shape
    x, dt, A, B, C, Dv, h0 = _inputs(n, T, D, S, seed=T)
    y_ref, h_ref = selective_scan_ref(x, dt, A, B, C, Dv, h0, return_last_state=True)
    y, h = selective_scan(x, dt, A, B, C, Dv, h0, return_last_state=True)
    assert torch.allclose(y.double(), y_ref.double(), rtol=1e-5, atol=1e-5)
    assert torch.allclose(h.double(), h_ref.double(), rtol=1e-5, atol=1e-5)
    # the reference itself equals a float64 loop written from the formula
    h64 = h0.clone()
    for t in range(T):
        h64 = torch.exp(dt[:, t, :, None] * A) * h64 + dt[:, t, :, None] * B[:, t, None, :] * x[:, t, :, None]
    assert torch.allclose(h_ref.double(), h64, rtol=1e-5, atol=1e-6)


def test_gradients_of_every_input_match_reference():
    args = [a.clone().requires_grad_(True) for a in _inputs(2, 9, 3, 4)]
    args2 = [a.detach().clone().requires_grad_(True) for a in args]
    (selective_scan(*args) ** 2).sum().backward()
    (selective_scan_ref(*args2) ** 2).sum().backward()
    for a, b in zip(args, args2, strict=True):
        assert torch.allclose(a.grad, b.grad, rtol=1e-4, atol=1e-5)


def test_state_update_is_one_step_of_the_scan():
    x, dt, A, B, C, Dv, h0 = _inputs(3, 5, 4, 2)
    y_ref, _ = selective_scan_ref(x, dt, A, B, C, Dv, h0, return_last_state=True)
    h = h0
    for t in range(5):
        y, h = selective_state_update(h, x[:, t], dt[:, t], A, B[:, t], C[:, t], Dv)
        assert torch.allclose(y.double(), y_ref[:, t].double(), rtol=1e-5, atol=1e-6)


def test_state_update_keeps_gradients_and_rejects_bad_shapes():
    x, dt, A, B, C, Dv, h0 = (t[:, 0] if t.dim() == 3 and t.shape[1] == 7 else t for t in _inputs())
    xg = x.clone().requires_grad_(True)
    y, h = selective_state_update(h0, xg, dt, A, B, C, Dv)
    y.sum().backward()  # training's open-loop rollout differentiates through the step
    assert xg.grad is not None and torch.isfinite(xg.grad).all()
    y_ref, _ = selective_state_update_ref(h0, x, dt, A, B, C, Dv)
    assert torch.allclose(y.detach(), y_ref)
    with pytest.raises(ValueError, match="B must be"):
        selective_state_update(h0, x, dt, A, B[:, :2], C, Dv)
    with pytest.raises(ValueError, match="h must be"):
        selective_state_update(h0[:, :2], x, dt, A, B, C, Dv)
    bad = dt.clone()
    bad[0, 0] = float("inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        selective_state_update(h0, x, bad, A, B, C, Dv)


def test_bad_inputs_are_rejected():
    x, dt, A, B, C, Dv, h0 = _inputs()
    with pytest.raises(ValueError, match="A must be"):
        selective_scan(x, dt, A[:, :2].T, B, C)
    with pytest.raises(ValueError, match="B must be"):
        selective_scan(x, dt, A, B[:, :3], C)
    bad = dt.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        selective_scan(x, bad, A, B, C)
    # check_finite=False (callers that validated dt, or must not wait for the GPU) skips only that test:
    # the NaN then shows in the output, and shape errors are still raised
    assert torch.isnan(selective_scan(x, bad, A, B, C, check_finite=False)).any()
    with pytest.raises(ValueError, match="B must be"):
        selective_scan(x, bad, A, B[:, :3], C, check_finite=False)
    with pytest.raises(ValueError, match="h0"):
        selective_scan(x, dt, A, B, C, Dv, h0[:, :1])


@pytest.mark.skipif(tuple(int(v) for v in __import__("numpy").__version__.split(".")[:2]) >= (2, 5),
                    reason="Triton 3.6's interpreter calls int() on 1-element arrays for scalar kernel arguments "
                           "(interpreter.py: `int(self.handle.data)`), which numpy >= 2.5 refuses; this project's "
                           "venv has numpy 2.2 (lerobot pins < 2.3), the device image 2.5.2")
def test_triton_kernels_match_reference_under_the_interpreter():
    """Forward + backward Triton kernels on CPU through TRITON_INTERPRET=1 (fp32 < 1e-5, bf16 < 1e-2)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).with_name("triton_interpret_check.py")
    env = dict(os.environ, TRITON_INTERPRET="1")
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]


def _resources_tool():
    """benchmarks/ssm_kernel_resources.py as a module (it builds the kernels for sm_90 without a GPU)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import ssm_kernel_resources

    return ssm_kernel_resources


def test_kernels_compile_for_hopper_without_a_gpu():
    """benchmarks/ssm_kernel_resources.py compiles the launch each kernel would get at the benchmark's headline shape
    for sm_90 on this CPU. The forwards (inference and training) keep their state tile in registers: no stack
    frame (spilled registers), each with as many MUFU (exp2) instructions per step as elements per thread. The Gluon
    kernels (ssm_gluon) compile too: the forwards with at most the 2 barriers of their dt check's max over the warps
    after the loop (the Triton forward has 13), the backward with at most 10: its staged windows' (5, around each
    window's copies, none between steps; unstaged, it has none) and the compiler's around the cached walk's
    shared-memory states (at T = 16 the default walks cached, chunks of 4: `training_chunk`)."""
    skr = _resources_tool()
    rows = {name: (launch, skr.compile_kernel(fn, sizes, launch))
            for name, fn, sizes, launch in skr.configs((512, 16, 512, 64), sweep=False)}
    # the default forward x 2 and backward, the one-step update, and the other kernel set's forward x 2 and backward
    assert len(rows) == 7
    gluon = [name for name in rows if "(Gluon)" in name]
    bars = {name: rows[name][1]["BAR.SYNC"] for name in gluon}
    from hclsm.kernels import ssm_triton

    bwd_name = f"backward (Gluon) (CHUNK {ssm_triton.training_chunk(16)})"
    bwd = bars.pop(bwd_name)
    assert len(gluon) == 3 and bwd <= 10 and max(bars.values()) <= 2, (bwd, bars)
    assert rows[bwd_name][0]["CACHE"] == 1 and rows[bwd_name][1]["stack_bytes"] == 0, rows[bwd_name]

    saved = dict(ssm_triton.BWD)
    try:
        ssm_triton.BWD["gluon_stage"] = 0
        _, launch = ssm_triton.bwd_launch(512, 64, 2, True, False, False, 512, 132)
        unstaged = skr.compile_kernel(ssm_triton.bwd_kernel(), {"T": 16, "Dm": 512, "S": 64, "NCK": 7}, launch)
    finally:
        ssm_triton.BWD.update(saved)
    assert launch["STAGE"] == 0 and unstaged["BAR.SYNC"] == 0, unstaged
    # the Gluon backward adds its gradients by atomic adds (BWD["gluon_atomics"]), relaxed: no fence around them
    gbwd = rows[bwd_name]
    assert gbwd[0]["ATOMICS"] == ssm_triton.BWD["gluon_atomics"] == 2, gbwd[0]
    assert gbwd[1]["RED/ATOM (global atomics)"] > 0 and gbwd[1]["MEMBAR"] == 0, gbwd[1]
    for name, (launch, r) in rows.items():
        assert 0 < r["registers"] <= 255, (name, r)
        assert (r["loop_body"] > 0) == (not name.startswith("one-step")), (name, r)  # the T loop; the update has none
        if name.startswith("forward"):
            assert r["stack_bytes"] == 0, (name, r)
            per_thread = launch["BLOCK_D"] * launch["BLOCK_S"] // (32 * r["num_warps"])
            assert r["MUFU"] == per_thread, (name, r)
    with pytest.raises(Exception, match="four positive integers"):
        skr.shape_arg("512,16,512")


@pytest.mark.skipif(tuple(int(v) for v in __import__("numpy").__version__.split(".")[:2]) >= (2, 5),
                    reason="Triton 3.6's interpreter refuses numpy >= 2.5 (see the interpreter test above)")
def test_scan_floor_kernel_matches_float64_and_builds_its_exps_as_asked(tmp_path):
    """benchmarks/ssm_scan_floor.py (issue 6's arithmetic floor): under Triton's interpreter every variant's y
    matches float64 arithmetic on the same values (the degree-5 polynomial exp2 as closely as MUFU's, < 1e-6; the
    degree-4 one < 1e-5), and built for sm_90 the MUFU variant has one MUFU.EX2 per state element a thread holds, the
    all-polynomial one none."""
    import json
    import os
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "ssm_scan_floor.py"
    r = subprocess.run([sys.executable, str(script), "--shape", "2,3,64,64", "--block-d", "32", "--out", str(tmp_path)],
                       env=dict(os.environ, TRITON_INTERPRET="1"), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    rows = json.loads((tmp_path / "ssm_scan_floor.json").read_text())["rows"]
    assert len(rows) == 10
    for row in rows:
        assert row["max_rel_err"] < (1e-5 if row["degree"] == 4 else 1e-6), row
    _resources_tool()  # puts benchmarks/ on the path
    import ssm_scan_floor

    mufu, poly = (ssm_scan_floor.build(ssm_scan_floor.VARIANTS[v], 5, 64, 4, (512, 16, 512, 64))
                  for v in ("mufu", "poly_4of4"))
    assert mufu["MUFU"] == 64 * 64 // 128 and poly["MUFU"] == 0, (mufu, poly)
    assert mufu["stack_bytes"] == poly["stack_bytes"] == 0


def test_forward_launches_compile_for_hopper_at_short_sequences():
    """The training forward's launch at T = 1, 2 (<= CHUNK: no chunk start stored) and 3 compiles for sm_90 with
    either kernel as the launch specialises it (an integer argument of 1 becomes a constant). At T = 1 the Gluon
    forward that stores chunk starts does not (Triton 3.6), so `launch_chunk` launches it without them."""
    import triton

    from hclsm.kernels import ssm_triton

    skr = _resources_tool()
    saved = dict(ssm_triton.FWD)
    try:
        for gluon in (False, True):
            ssm_triton.FWD.update(gluon=gluon, gluon_training=gluon)
            for T in (1, 2, 3):
                chunk = ssm_triton.launch_chunk(T, 2)
                assert (chunk is None) == (T <= 2)
                _, launch = ssm_triton.fwd_launch(5, 3, chunk, True, True, True, True)
                nck = max(1, triton.cdiv(T, 2) - 1)
                r = skr.compile_kernel(ssm_triton.fwd_kernel(chunk), {"T": T, "Dm": 5, "S": 3, "NCK": nck}, launch)
                assert r["registers"] > 0, (gluon, T, r)
    finally:
        ssm_triton.FWD.update(saved)


def test_backward_launches_compile_for_hopper_at_short_sequences():
    """The backward's launch at T = 1, 2, 3 and 5 (a last window of 1 step) compiles for sm_90 as the launch
    specialises it. At T = 1 (a constant in the build) the staged walk does not (Triton 3.6; the GPU check found it,
    session 43), so `bwd_launch` walks unstaged there; from T = 2 it stages."""
    import triton

    from hclsm.kernels import ssm_triton

    skr = _resources_tool()
    for T in (1, 2, 3, 5):
        _, launch = ssm_triton.bwd_launch(5, 3, 2, True, True, True, 1, 1, True, T)
        if ssm_triton.ssm_gluon.AVAILABLE and ssm_triton.BWD["gluon"]:
            assert launch["STAGE"] == (0 if T == 1 else ssm_triton.BWD["gluon_stage"]), (T, launch)
        nck = max(1, triton.cdiv(T, 2) - 1)
        r = skr.compile_kernel(ssm_triton.bwd_kernel(), {"T": T, "Dm": 5, "S": 3, "NCK": nck}, launch)
        assert r["registers"] > 0, (T, r)


def test_training_chunk_is_the_cached_walks_where_it_applies(monkeypatch):
    """The training forward stores a chunk start every BWD["gluon_cache"] steps (4) where the Gluon backward walks
    cached: staged (fp32 inputs, T > 1) with that chunk dividing T and the staged window; elsewhere every CHUNK (2)
    steps, and the backward's launch is uncached. The cached launch builds for sm_90 at T = 4, 8 and 12."""
    import triton

    from hclsm.kernels import ssm_gluon, ssm_triton

    skr = _resources_tool()
    monkeypatch.setitem(ssm_triton.BWD, "gluon", True)
    monkeypatch.setitem(ssm_triton.BWD, "gluon_stage", 4)
    monkeypatch.setitem(ssm_triton.BWD, "gluon_cache", 4)
    monkeypatch.setattr(ssm_triton, "CHUNK", 2)
    if not ssm_gluon.AVAILABLE:
        assert ssm_triton.training_chunk(16) == 2
        return
    for T, fp32, chunk in ((16, True, 4), (8, True, 4), (4, True, 4), (6, True, 2), (17, True, 2), (1, True, 2),
                           (16, False, 2)):
        assert ssm_triton.training_chunk(T, fp32) == chunk, (T, fp32)
        cache = ssm_triton.bwd_launch(5, 3, chunk, True, True, True, 1, 1, fp32, T)[1]["CACHE"]
        assert cache == (chunk == 4), (T, fp32, cache)
    for T in (4, 8, 12):
        _, launch = ssm_triton.bwd_launch(5, 3, 4, True, True, True, 1, 1, True, T)
        r = skr.compile_kernel(ssm_triton.bwd_kernel(), {"T": T, "Dm": 5, "S": 3, "NCK": max(1, triton.cdiv(T, 4) - 1)},
                               launch)
        assert launch["CACHE"] == 1 and r["registers"] > 0, (T, r)
    monkeypatch.setitem(ssm_triton.BWD, "gluon_cache", 0)  # off: CHUNK everywhere, never cached
    assert ssm_triton.training_chunk(16) == 2
    assert ssm_triton.bwd_launch(5, 3, 2, True, True, True, 1, 1, True, 16)[1]["CACHE"] == 0
    monkeypatch.setitem(ssm_triton.BWD, "gluon_cache", 4)
    monkeypatch.setitem(ssm_triton.BWD, "gluon", False)  # ssm_triton's backward has no cached walk
    assert ssm_triton.training_chunk(16) == 2


def test_dt_check_flag_is_zero_and_kept_per_thread():
    """The forward's dt check raises a flag kept between calls (no fill kernel a call): one zero flag per device,
    stream and thread, the same tensor on every call from one thread, another thread's its own. (That a failed check
    zeroes it again: the interpreter check, a finite dt after a NaN.)"""
    import threading

    from hclsm.kernels import ssm_triton

    cpu = torch.device("cpu")
    mine = ssm_triton._dt_flag(cpu)
    assert mine is ssm_triton._dt_flag(cpu) and mine.shape == (1,) and mine.item() == 0.0
    other = []
    t = threading.Thread(target=lambda: other.append(ssm_triton._dt_flag(cpu)))
    t.start()
    t.join()
    assert other[0] is not mine and other[0].item() == 0.0


def test_backward_writes_partials_in_deterministic_mode():
    """Atomic adds sum in whatever order the programs run; under torch.use_deterministic_algorithms(True) both
    backwards write per-program partials instead (summed in a fixed order); outside it the Gluon one adds all four
    gradients atomically."""
    from hclsm.kernels import ssm_triton

    saved = torch.are_deterministic_algorithms_enabled()
    try:
        torch.use_deterministic_algorithms(True)
        assert ssm_triton.bwd_launch(512, 64, 2, True, False, False, 512, 132)[1].get("ATOMICS", 0) == 0
        before = ssm_triton.BWD["gluon"]
        ssm_triton.BWD["gluon"] = False
        try:
            assert ssm_triton.bwd_launch(512, 64, 2, True, False, False, 512, 132)[1]["PARTIALS"]
        finally:
            ssm_triton.BWD["gluon"] = before
    finally:
        torch.use_deterministic_algorithms(saved)
    if ssm_triton.ssm_gluon.AVAILABLE and ssm_triton.BWD["gluon"]:
        assert ssm_triton.bwd_launch(512, 64, 2, True, False, False, 512, 132)[1]["ATOMICS"] == 2


def test_backward_tracks_per_program_divide_the_tracks():
    """bwd_tracks gives every backward program the same number of tracks: the largest divisor of the track count up
    to BWD["tracks"] (the dA partials are one slice per program), and one track a program where more would leave
    fewer than 8 programs per multiprocessor."""
    from hclsm.kernels import ssm_triton

    before = ssm_triton.BWD["tracks"]
    try:
        ssm_triton.BWD["tracks"] = 4
        assert [ssm_triton.bwd_tracks(n, 16, 1) for n in (512, 6, 7, 1, 9)] == [4, 3, 1, 1, 3]
        assert ssm_triton.bwd_tracks(512, 16, 132) == 4  # 2,048 programs on an H100
        assert ssm_triton.bwd_tracks(128, 4, 132) == 1  # 512 programs: all of them needed
        assert ssm_triton.bwd_tracks(264, 8, 132) == 2  # 4 tracks would leave 528 programs; 2 leave 1,056
        ssm_triton.BWD["tracks"] = 1
        assert ssm_triton.bwd_tracks(512, 16, 132) == 1
    finally:
        ssm_triton.BWD["tracks"] = before


def test_gluon_threads_per_row_fit_the_tile():
    """ssm_gluon.threads_per_row: TS divides BLOCK_S (each thread holds BLOCK_S / TS whole states of a row), keeps
    the preferred 4 (8) at the default tiles, and grows only where the warps' rows would outnumber BLOCK_D."""
    from hclsm.kernels.ssm_gluon import threads_per_row

    assert threads_per_row(64, 64, 2) == 4 and threads_per_row(64, 16, 1, prefer=8) == 8
    assert threads_per_row(1, 8, 2) == 1 and threads_per_row(4, 4, 2) == 4  # S = 1; a 4-state tile
    for bs in (1, 2, 4, 8, 16, 32, 64, 128):
        for bd in (1, 2, 8, 16, 64):
            for warps in (1, 2, 4):
                ts = threads_per_row(bs, bd, warps)
                assert bs % ts == 0 and 32 % ts == 0, (bs, bd, warps, ts)
                assert (32 // ts) * warps <= bd or ts == min(32, bs), (bs, bd, warps, ts)


def test_kernel_choice_follows_the_defaults_and_falls_back_without_gluon(monkeypatch):
    """By default the forward without gradients and the backward are ssm_gluon's and the training forward is
    ssm_triton's; a Triton without Gluon (ssm_gluon.AVAILABLE False) gets ssm_triton's kernels and launch options."""
    from hclsm.kernels import ssm_gluon, ssm_triton

    monkeypatch.setitem(ssm_triton.FWD, "gluon", True)
    monkeypatch.setitem(ssm_triton.FWD, "gluon_training", False)
    monkeypatch.setitem(ssm_triton.BWD, "gluon", True)
    assert ssm_triton.fwd_kernel(None) is ssm_gluon._fwd and ssm_triton.bwd_kernel() is ssm_gluon._bwd
    assert ssm_triton.fwd_kernel(2) is ssm_triton._fwd
    assert "TS" in ssm_triton.fwd_launch(512, 64, None, True, False, False)[1]
    monkeypatch.setattr(ssm_gluon, "AVAILABLE", False)
    assert ssm_triton.fwd_kernel(None) is ssm_triton._fwd and ssm_triton.bwd_kernel() is ssm_triton._bwd
    assert "TS" not in ssm_triton.fwd_launch(512, 64, None, True, False, False)[1]
    assert "PARTIALS" in ssm_triton.bwd_launch(512, 64, 2, True, False, False)[1]


def test_gluon_launches_keep_32_states_a_thread_at_large_state_sizes():
    """The Gluon kernels' tile shrinks its channels, not its per-thread share, as S grows (at S = 256 a 16-channel
    tile spilled registers when built for sm_90): at most 32 fp32 states a thread for S up to 1,024."""
    from hclsm.kernels import ssm_triton

    for S in (8, 16, 32, 64, 256, 1024):
        for launch in (ssm_triton.fwd_launch(512, S, None, True, False, False)[1],
                       ssm_triton.bwd_launch(512, S, 2, True, False, False)[1]):
            assert launch["BLOCK_D"] * launch["BLOCK_S"] // (32 * launch["num_warps"]) <= 32, (S, launch)
