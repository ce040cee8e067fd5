"""Benchmark: the time of one training step (forward, losses, backward, AdamW) with the
per-(plane, pixel) MLPs as batched GEMMs (how `models.train` runs them) against the layout that
ONNX export keeps (Conv3d, `W @ x`), and with `--bf16` the GEMM layout under bfloat16 autocast
(`models.train --autocast bf16`), alternating in the same run on the same batch (issue 4).

    python -m models.bench_train --data DIR [--config edge] [--batch 4] [--steps 6] [--bf16] [--json OUT]

`DIR` is a `models.scenes` folder (its first training room gives the batch). Prints the median
seconds per step of each variant, their ratios to the export layout, and steps/s; the learning
rate is tiny so the weights hardly move between the timed steps.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from edge_app.machine import format_machine, machine_info

from .data import TrainSet, load_sequence
from .losses import total_loss
from .network import CONFIGS, DoubleTake, export_layout
from .train import forward

LAYOUTS = ("gemm", "export")


def bench(data: Path, config: str = "edge", batch: int = 4, steps: int = 6, threads: int | None = None,
          bf16: bool = False, log=print) -> dict:
    """Median seconds per training step of each variant (`LAYOUTS`, plus "bf16" with `bf16`),
    steps alternating, after one untimed warm-up step of each."""
    if threads:
        torch.set_num_threads(threads)
    cfg = CONFIGS[config]
    meta = json.loads((data / "splits.json").read_text())
    seq = load_sequence(data / f"scene_{meta['train'][0]:05d}", cfg.image_wh)
    ds = TrainSet([seq], cfg.sources, augment=True, seed=0)
    if len(ds) < batch:
        raise SystemExit(f"{seq.name}: {len(ds)} training samples, fewer than --batch {batch}")
    b = torch.utils.data.default_collate([ds[i] for i in range(batch)])
    torch.manual_seed(0)
    net = DoubleTake(cfg).train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-9)

    def step(variant: str) -> float:
        t0 = time.perf_counter()
        with export_layout() if variant == "export" else contextlib.nullcontext():
            outs = forward(net, b, "bf16" if variant == "bf16" else "none")
            loss, _ = total_loss(outs[::-1], b["gt"], b["K_out"], b["world_T_cur"], b["src_gt"], b["world_T_src"])
            opt.zero_grad()
            loss.backward()
        opt.step()
        return time.perf_counter() - t0

    variants = LAYOUTS + (("bf16",) if bf16 else ())
    times = {k: [] for k in variants}
    for k in variants:
        step(k)
    t_start = time.perf_counter()
    for i in range(steps):
        for k in variants:
            times[k].append(step(k))
        rate = (i + 1) / (time.perf_counter() - t_start)
        log(f"step round {i + 1}/{steps}: " + ", ".join(f"{k} {times[k][-1]:.2f} s" for k in variants)
            + f" [ETA {(steps - i - 1) / rate:.0f} s]")
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"config": config, "batch": batch, "steps": steps, "threads": torch.get_num_threads(),
            "scene": seq.name, "seconds_per_step": times,
            "median_s_per_step": med, "steps_per_s": {k: 1 / v for k, v in med.items()},
            "gemm_over_export": med["gemm"] / med["export"],
            **({"bf16_over_export": med["bf16"] / med["export"], "bf16_over_gemm": med["bf16"] / med["gemm"]}
               if bf16 else {})}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="a models.scenes folder (splits.json)")
    ap.add_argument("--config", default="edge", choices=sorted(CONFIGS))
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=6, help="timed steps per variant")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--bf16", action="store_true", help="also time the GEMM layout under bf16 autocast")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    if not (a.data / "splits.json").is_file():
        raise SystemExit(f"{a.data}: no splits.json (make one with python -m models.scenes)")
    if a.steps < 1 or a.batch < 1:
        raise SystemExit("--steps and --batch must be at least 1")
    r = bench(a.data, a.config, a.batch, a.steps, a.threads, a.bf16)
    print(f"training step, {r['config']} config, batch {r['batch']}, {r['threads']} threads, "
          f"median of {r['steps']} (alternating):")
    for k in r["median_s_per_step"]:
        print(f"  {k:7s} {r['median_s_per_step'][k]:.3f} s/step  {r['steps_per_s'][k]:.2f} steps/s")
    print(f"  gemm / export: {r['gemm_over_export']:.2f}"
          + (f", bf16 / export: {r['bf16_over_export']:.2f}, bf16 / gemm: {r['bf16_over_gemm']:.2f}"
             if "bf16_over_gemm" in r else ""))
    machine = machine_info()
    print(format_machine(machine))
    if a.json:
        a.json.write_text(json.dumps({"machine": machine, **r}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
