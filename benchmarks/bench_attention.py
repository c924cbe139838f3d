"""Decoupled vs vanilla decoder self-attention, side by side: time, peak memory and scaling in N x Nv.

Measures, in one run and at N x Nv = 50x20, 100x20 and 100x40 queries (C = 256, 8 heads by default),
(a) the self-attention block alone and (b) the whole MapDecoder (6 layers, BEV input (B, C, 100, 50),
i.e. 60 x 30 m at 0.6 m) with decoder.self_attn set to each kind, each forward-only (eval, no_grad)
and forward+backward (train, gradients into the parameters and the query/pos tensors):

- time: median wall time (time.perf_counter, torch.cuda.synchronize on CUDA) over R repeats after W
  warm-ups, the kinds interleaved per repeat in alternating order so that machine noise hits both alike;
- peak memory, in MB above what the model and inputs hold: on CUDA max_memory_allocated over one call
  minus memory_allocated before it; on CPU the growth of the process peak RSS over one call (after
  one warm-up), in a fresh subprocess per (size, kind, scope, mode) cell: coarse (pages, not tensors)
  but comparable side by side. The peak is VmHWM, reset to the current RSS (/proc/self/clear_refs)
  just before the call, not ru_maxrss (a spawned child's starts at its parent's peak; a warm-up sets
  it); glibc returns freed blocks >= 64 KiB to the OS (MALLOC_MMAP_THRESHOLD_) so none is reused unseen.

Then fits the scaling exponent (least-squares slope of log time, and of log memory, vs log(N Nv)) per
kind, scope and mode, next to the paper's claim (decoupled ~1.5, vanilla ~2); reports decoupled/vanilla
ratios per size, with the block's analytic MAC ratio.

    python -m benchmarks.bench_attention [--device cuda|cpu] [--dim 256] [--heads 8] [--batch 1]
        [--repeats 20] [--warmup 3] [--dropout 0.1] [--quick]

--quick (smoke test): 50x20 only, 3 repeats, 1 warm-up; records attention_quick.json instead.
On CUDA the records are attention_gpu.json / attention_quick_gpu.json, beside the CPU ones.
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from benchmarks.common import record
from shared.model.attention import build_self_attention
from shared.model.config import DecoderConfig
from shared.model.decoder import MapDecoder

ROOT = Path(__file__).resolve().parent.parent
SIZES = ((50, 20), (100, 20), (100, 40))
KINDS = ("vanilla", "decoupled")
SCOPES = ("block", "decoder")
MODES = ("fwd", "fwd+bwd")
BEV_HW = (100, 50)  # 60 x 30 m at 0.6 m
LAYERS = 6
PAPER_EXPONENT = {"vanilla": 2.0, "decoupled": 1.5}


class Block(nn.Module):
    """The self-attention block with its (B, N, Nv, C) query and pos tensors, which take gradients."""

    def __init__(self, kind: str, n: int, nv: int, args: argparse.Namespace) -> None:
        super().__init__()
        self.attn = build_self_attention(kind, args.dim, args.heads, args.dropout)
        self.x = nn.Parameter(torch.randn(args.batch, n, nv, args.dim))
        self.pos = nn.Parameter(torch.randn(args.batch, n, nv, args.dim))

    def forward(self) -> Tensor:
        return self.attn(self.x, self.pos).sum()


class Decoder(nn.Module):
    """The whole MapDecoder on a fixed random BEV, reduced to a scalar over every layer's outputs."""

    def __init__(self, kind: str, n: int, nv: int, args: argparse.Namespace) -> None:
        super().__init__()
        cfg = DecoderConfig(
            instances=n, points=nv, layers=LAYERS, heads=args.heads, self_attn=kind, dropout=args.dropout
        )
        self.decoder = MapDecoder(cfg, args.dim)
        self.register_buffer("bev", torch.randn(args.batch, args.dim, *BEV_HW))

    def forward(self) -> Tensor:
        outputs = self.decoder(self.bev)
        return sum(o["pred_logits"].sum() + o["pred_points"].sum() for o in outputs)


def build(kind: str, scope: str, mode: str, n: int, nv: int, args: argparse.Namespace) -> nn.Module:
    torch.manual_seed(0)
    model = (Block if scope == "block" else Decoder)(kind, n, nv, args)
    return model.train(mode == "fwd+bwd").to(args.device)


def step(model: nn.Module, mode: str) -> None:
    if mode == "fwd":
        with torch.no_grad():
            model()
    else:
        model.zero_grad(set_to_none=True)
        model().backward()


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(model: nn.Module, mode: str, device: str) -> float:
    sync(device)
    start = time.perf_counter()
    step(model, mode)
    sync(device)
    return time.perf_counter() - start


def cuda_peak_mb(model: nn.Module, mode: str, device: str) -> float:
    """Peak growth over one call, with the timed calls' parameter gradients already held (as the
    CPU measurement, which resets its high-water mark after a warm-up, holds them too)."""
    step(model, mode)  # a warm-up: the gradients it leaves count as held, not as the call's
    sync(device)
    before = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    step(model, mode)
    sync(device)
    return (torch.cuda.max_memory_allocated(device) - before) / 2**20


def vm_hwm_mb() -> float:
    """This process's own peak RSS (VmHWM); unlike ru_maxrss it does not inherit the parent's."""
    line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024


def rss_cell(spec: str, args: argparse.Namespace) -> None:
    """Child process: print the peak-RSS growth (MB) over one call of one cell, after one warm-up."""
    kind, scope, mode, size = spec.split(",")
    model = build(kind, scope, mode, *parse_size(size), args)
    step(model, mode)
    gc.collect()
    Path("/proc/self/clear_refs").write_text("5")  # Linux >= 4.0: reset the high-water mark to the RSS
    before = vm_hwm_mb()
    step(model, mode)
    print(vm_hwm_mb() - before)


def cpu_peak_mb(kind: str, scope: str, mode: str, n: int, nv: int, args: argparse.Namespace) -> float:
    cell = f"--rss-cell={kind},{scope},{mode},{n}x{nv}"
    options = f"--dim={args.dim} --heads={args.heads} --batch={args.batch} --dropout={args.dropout}"
    cmd = [sys.executable, "-m", "benchmarks.bench_attention", "--device=cpu", cell, *options.split()]
    env = os.environ | {"MALLOC_MMAP_THRESHOLD_": "65536"}  # glibc: big blocks go back to the OS when freed
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def block_macs(kind: str, n: int, nv: int, c: int) -> int:
    """Multiply-adds of one self-attention block (batch 1): 4 Q C^2 per MultiheadAttention's
    projections, plus QK^T and AV: 2 Q^2 C (vanilla) or 2 Q (N + Nv) C (decoupled, two attentions)."""
    q = n * nv
    if kind == "vanilla":
        return 4 * q * c * c + 2 * q * q * c
    return 2 * 4 * q * c * c + 2 * q * (n + nv) * c


def slope(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of log y vs log x; None with under two sizes or a non-positive value."""
    if len(xs) < 2 or min(ys) <= 0:
        return None
    return round(float(np.polyfit(np.log(xs), np.log(ys), 1)[0]), 2)


def parse_size(text: str) -> tuple[int, int]:
    n, nv = text.lower().split("x")
    return int(n), int(nv)


def measure(scope: str, mode: str, n: int, nv: int, args: argparse.Namespace) -> list[dict]:
    models = {kind: build(kind, scope, mode, n, nv, args) for kind in KINDS}
    for _ in range(args.warmup):
        for kind in KINDS:
            step(models[kind], mode)
    times: dict[str, list[float]] = {kind: [] for kind in KINDS}
    for r in range(args.repeats):
        for kind in KINDS if r % 2 == 0 else KINDS[::-1]:
            times[kind].append(timed(models[kind], mode, args.device))
    cells = []
    for kind in KINDS:
        if args.device.startswith("cuda"):
            peak = cuda_peak_mb(models[kind], mode, args.device)
        else:
            peak = cpu_peak_mb(kind, scope, mode, n, nv, args)
        ms = [round(t * 1e3, 3) for t in times[kind]]
        cells.append(
            {"size": f"{n}x{nv}", "queries": n * nv, "scope": scope, "mode": mode, "kind": kind}
            | {"median_ms": round(statistics.median(ms), 3), "times_ms": ms, "peak_mb": round(peak, 2)}
        )
    del models
    gc.collect()
    if args.device.startswith("cuda"):
        torch.cuda.empty_cache()
    return cells


def summarize(get: dict, sizes: tuple, macs: dict) -> tuple[list[dict], list[dict]]:
    """Print the side-by-side table and the exponents; return the ratios and the exponents."""
    ratios, exponents = [], []
    print(f"\n{'scope':8} {'mode':8} {'size':7} {'vanilla ms':>11} {'decoup ms':>10} {'ratio':>6}", end="")
    print(f" {'vanilla MB':>11} {'decoup MB':>10} {'ratio':>6} {'MAC ratio':>9}")
    for scope in SCOPES:
        for mode in MODES:
            for n, nv in sizes:
                size = f"{n}x{nv}"
                v, d = get[scope, mode, size, "vanilla"], get[scope, mode, size, "decoupled"]
                t_ratio = round(d["median_ms"] / v["median_ms"], 3)
                m_ratio = round(d["peak_mb"] / v["peak_mb"], 3) if v["peak_mb"] > 0 else None
                mac = round(macs[size]["decoupled"] / macs[size]["vanilla"], 3) if scope == "block" else None
                ratios.append({"scope": scope, "mode": mode, "size": size, "time": t_ratio})
                ratios[-1] |= {"memory": m_ratio, "block_macs": mac}
                print(f"{scope:8} {mode:8} {size:7} {v['median_ms']:11.2f} {d['median_ms']:10.2f}", end="")
                mem = "-" if m_ratio is None else f"{m_ratio:.2f}"
                print(f" {t_ratio:6.2f} {v['peak_mb']:11.1f} {d['peak_mb']:10.1f} {mem:>6}", end="")
                print("" if mac is None else f" {mac:9.2f}")
            for kind in KINDS:
                row = [get[scope, mode, f"{n}x{nv}", kind] for n, nv in sizes]
                queries = [float(c["queries"]) for c in row]
                exponents.append(
                    {"scope": scope, "mode": mode, "kind": kind, "paper": PAPER_EXPONENT[kind]}
                    | {"time": slope(queries, [c["median_ms"] for c in row])}
                    | {"memory": slope(queries, [c["peak_mb"] for c in row])}
                )
    print(f"\nscaling exponent in N*Nv ({len(sizes)} sizes; paper: decoupled ~1.5, vanilla ~2)")
    print(f"{'scope':8} {'mode':8} {'kind':10} {'time':>6} {'memory':>7} {'paper':>6}")
    for e in exponents:
        t, m = ("-" if e[k] is None else f"{e[k]:.2f}" for k in ("time", "memory"))
        print(f"{e['scope']:8} {e['mode']:8} {e['kind']:10} {t:>6} {m:>7} {e['paper']:6.1f}")
    return ratios, exponents


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--dropout", type=float, default=0.1, help="DecoderConfig's default")
    parser.add_argument("--quick", action="store_true", help="smoke test: 50x20, 3 repeats, 1 warm-up")
    parser.add_argument("--rss-cell", help=argparse.SUPPRESS)  # internal: one CPU memory cell
    args = parser.parse_args()
    torch.manual_seed(0)
    np.random.seed(0)
    if args.rss_cell:
        rss_cell(args.rss_cell, args)
        return
    sizes = SIZES[:1] if args.quick else SIZES
    if args.quick:
        args.repeats, args.warmup = 3, 1
    device_name = torch.cuda.get_device_name(args.device) if args.device.startswith("cuda") else "cpu"
    print(
        f"device {device_name}, torch {torch.__version__}, C={args.dim}, heads={args.heads}, B={args.batch}"
    )

    cells = [
        c for scope in SCOPES for mode in MODES for n, nv in sizes for c in measure(scope, mode, n, nv, args)
    ]
    get = {(c["scope"], c["mode"], c["size"], c["kind"]): c for c in cells}
    macs = {f"{n}x{nv}": {k: block_macs(k, n, nv, args.dim) * args.batch for k in KINDS} for n, nv in sizes}

    ratios, exponents = summarize(get, sizes, macs)
    block = [r for r in ratios if r["scope"] == "block" and r["mode"] == "fwd"]
    grow = f", {block[-1]['time']:.2f} at {block[-1]['size']}" if len(block) > 1 else ""
    notes = (
        f"At {block[0]['size']} the linear projections (4 Q C^2 MACs per MultiheadAttention; decoupled "
        "runs two) cost about as much as vanilla's attention (2 Q^2 C): decoupled has "
        f"{block[0]['block_macs']:.2f}x vanilla's block MACs there, measured block forward time ratio "
        f"{block[0]['time']:.2f}{grow}. "
        "The whole decoder adds work linear in N*Nv (deformable cross-attention, FFN, heads), so its "
        "ratios sit closer to 1 and its exponents lower. nn.MultiheadAttention (need_weights=False) runs "
        "scaled_dot_product_attention, whose fused kernels need not store the Q x Q attention matrix, so "
        "vanilla memory can grow much slower than (N*Nv)^2. CPU peak memory is process peak-RSS growth "
        "(VmHWM, fresh subprocess per cell): coarse but comparable side by side."
    )
    result = {
        "device": device_name,
        "torch": torch.__version__,
        "config": {"dim": args.dim, "heads": args.heads, "batch": args.batch, "dropout": args.dropout}
        | {"layers": LAYERS, "bev_hw": list(BEV_HW), "repeats": args.repeats, "warmup": args.warmup},
        "sizes": [f"{n}x{nv}" for n, nv in sizes],
        "memory_method": "cuda max_memory_allocated - allocated before"
        if args.device.startswith("cuda")
        else "cpu VmHWM growth over one call after a reset, fresh subprocess per cell",
        "cells": cells,
        "ratios_decoupled_over_vanilla": ratios,
        "exponents": exponents,
        "block_macs": macs,
        "notes": notes,
    }
    gpu = "_gpu" if args.device.startswith("cuda") else ""  # keep the CPU record beside it
    name = ("attention_quick" if args.quick else "attention") + gpu
    path = record(name, result)
    print(f"\n{notes}\nrecorded {path}")


if __name__ == "__main__":
    main()
