"""Benchmark: onnxruntime latency of the per-keyframe graphs for the `paper` and `edge` configs and
single-knob variants of `edge`, to show what each speed-for-quality choice buys (issue 4).

    python -m models.bench_model [--runs 7] [--threads 2] [--json OUT]

Each variant is exported (fp32, untrained weights: latency does not depend on them) and both
graphs are timed on the same inputs; the table gives medians and the ratio to `edge` measured
in the same run. Needs the `train` extra (torch, onnx) to export.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from edge_app.machine import format_machine, machine_info

from .export import PREDICT_INPUTS, example_inputs, export
from .network import CONFIGS, DoubleTake

EDGE = CONFIGS["edge"]
PAPER = CONFIGS["paper"]


def variants() -> list[tuple[str, object]]:
    r = dataclasses.replace
    return [
        ("edge (shipped)", EDGE),
        ("edge, 7 sources", r(EDGE, name="e-s7", sources=7)),
        ("edge, 2 sources", r(EDGE, name="e-s2", sources=2)),
        ("edge, 64 planes", r(EDGE, name="e-d64", planes=64)),
        ("edge, matching MLP 128 wide", r(EDGE, name="e-m128", match_hidden=128)),
        ("edge, paper-width encoders and U-Net", r(EDGE, name="e-wide", stem_channels=PAPER.stem_channels,
                                                   pyramid=PAPER.pyramid, cv_channels=PAPER.cv_channels,
                                                   dec_channels=PAPER.dec_channels)),
        ("edge at 512x384 (cost volume 128x96)", r(EDGE, name="e-512", image_wh=(512, 384))),
        ("paper", PAPER),
    ]


def median_run_ms(session, feeds: dict, runs: int) -> float:
    """Median wall time (ms) of `runs` runs of an onnxruntime session after 2 warm-up runs;
    `feeds` may hold more inputs than the session takes."""
    names = [i.name for i in session.get_inputs()]
    f = {k: feeds[k] for k in names}
    for _ in range(2):
        session.run(None, f)
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        session.run(None, f)
        ts.append((time.perf_counter() - t0) * 1000)
    return float(np.median(ts))


def bench(runs: int = 7, threads: int = 2, log=print) -> list[dict]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, cfg in variants():
            torch.manual_seed(0)
            net = DoubleTake(cfg).eval()
            paths = export(net, Path(tmp) / cfg.name)
            ex = {k: v.numpy() for k, v in example_inputs(net).items()}
            W, H = cfg.image_wh
            enc = ort.InferenceSession(str(paths["encoder"]), so, providers=["CPUExecutionProvider"])
            pred = ort.InferenceSession(str(paths["predict"]), so, providers=["CPUExecutionProvider"])
            e_ms = median_run_ms(enc, {"rgb": np.zeros((1, 3, H, W), np.float32)}, runs)
            p_ms = median_run_ms(pred, {k: ex[k] for k in PREDICT_INPUTS}, max(3, runs // 2) if cfg is PAPER else runs)
            rows.append({"variant": label, "config": dataclasses.asdict(cfg),
                         "params_m": round(sum(p.numel() for p in net.parameters()) / 1e6, 3),
                         "encoder_ms": round(e_ms, 2), "predict_ms": round(p_ms, 2)})
            log(f"{label}: encoder {e_ms:.1f} ms, predict {p_ms:.1f} ms")
    base = rows[0]["encoder_ms"] + rows[0]["predict_ms"]
    for r in rows:
        r["ratio_to_edge"] = round((r["encoder_ms"] + r["predict_ms"]) / base, 2)
    return rows


def format_table(rows: list[dict], threads: int) -> str:
    out = [f"onnxruntime fp32, {threads} threads, medians (encoder: one frame; predict: one keyframe)",
           f"{'variant':40s} {'params M':>9s} {'encoder ms':>11s} {'predict ms':>11s} {'x edge':>7s}",
           "-" * 82]
    out += [f"{r['variant']:40s} {r['params_m']:9.2f} {r['encoder_ms']:11.1f} {r['predict_ms']:11.1f} "
            f"{r['ratio_to_edge']:7.2f}" for r in rows]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    rows = bench(a.runs, a.threads)
    print(format_table(rows, a.threads))
    machine = machine_info()
    print(format_machine(machine))
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": machine, "threads": a.threads, "runs": a.runs, "rows": rows},
                                           indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
