"""Benchmark: the cost-volume warp on these CPUs, to choose the `edge` model's sizes (issue 4).

For S source frames, D fronto-parallel depth planes and C-channel matching features at HxW, the
plane sweep samples every source's features at D x H x W points. Two ways are timed:
- onnxruntime `GridSample` (bilinear, opset 16), what a torch `grid_sample` exports to, with the
  per-source dot product against the current frame's features that forms the cost;
- OpenCV `warpPerspective`: for a fronto-parallel plane the warp is a homography, and OpenCV
  warps 4 channels per call with SIMD; the dot product in numpy.
Run: `python -m models.bench_warp [--json OUT] [--repeats N]` (needs the `train` extra: onnx).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from edge_app.machine import format_machine, machine_info

CONFIGS = [  # name, sources, planes, channels, H, W
    ("paper 7x64 @128x96", 7, 64, 16, 96, 128),
    ("7x32 @128x96", 7, 32, 16, 96, 128),
    ("4x64 @128x96", 4, 64, 16, 96, 128),
    ("4x32 @128x96", 4, 32, 16, 96, 128),
    ("2x32 @128x96", 2, 32, 16, 96, 128),
    ("4x64 @64x48", 4, 64, 16, 48, 64),
    ("7x64 @64x48", 7, 64, 16, 48, 64),
    ("4x32 @64x48", 4, 32, 16, 48, 64),
]


def gridsample_model(S: int, D: int, C: int, H: int, W: int) -> bytes:
    """ONNX graph: feats (S,C,H,W), grid (S,D*H,W,2), ref (1,C,H,W) -> cost (S,D,H,W) (dot product)."""
    import onnx
    from onnx import TensorProto, helper
    nodes = [
        helper.make_node("GridSample", ["feats", "grid"], ["warped"], mode="linear",
                         padding_mode="zeros", align_corners=0),
        helper.make_node("Reshape", ["warped", "shape5"], ["warped5"]),      # S,C,D,H,W
        helper.make_node("Mul", ["warped5", "ref5"], ["prod"]),
        helper.make_node("ReduceSum", ["prod", "axis1"], ["cost"], keepdims=0),
    ]
    inits = [helper.make_tensor("shape5", TensorProto.INT64, [5], [S, C, D, H, W]),
             helper.make_tensor("axis1", TensorProto.INT64, [1], [1])]
    graph = helper.make_graph(
        nodes, "warp",
        [helper.make_tensor_value_info("feats", TensorProto.FLOAT, [S, C, H, W]),
         helper.make_tensor_value_info("grid", TensorProto.FLOAT, [S, D * H, W, 2]),
         helper.make_tensor_value_info("ref5", TensorProto.FLOAT, [1, C, 1, H, W])],
        [helper.make_tensor_value_info("cost", TensorProto.FLOAT, [S, D, H, W])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 20)])
    model.ir_version = 9
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _homographies(S: int, D: int, K: np.ndarray, rng) -> np.ndarray:
    """S x D homographies src <- current for planes z = d (log-spaced 0.25..5 m), random poses."""
    depths = np.exp(np.linspace(np.log(0.25), np.log(5.0), D))
    Kinv = np.linalg.inv(K)
    Hs = np.zeros((S, D, 3, 3))
    n = np.array([0, 0, 1.0])
    for s in range(S):
        ang = rng.normal(scale=0.05, size=3)
        R = cv2.Rodrigues(ang)[0]
        t = rng.normal(scale=0.1, size=3)
        for j, d in enumerate(depths):
            Hs[s, j] = K @ (R + np.outer(t, n) / d) @ Kinv
    return Hs


def time_gridsample(S, D, C, H, W, repeats: int, threads: int = 2) -> float:
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(gridsample_model(S, D, C, H, W), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {"feats": rng.normal(size=(S, C, H, W)).astype(np.float32),
             "grid": rng.uniform(-1, 1, size=(S, D * H, W, 2)).astype(np.float32),
             "ref5": rng.normal(size=(1, C, 1, H, W)).astype(np.float32)}
    sess.run(None, feeds)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(None, feeds)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def time_cv2(S, D, C, H, W, repeats: int) -> float:
    rng = np.random.default_rng(0)
    K = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1]])
    Hs = _homographies(S, D, K, rng)
    feats = [rng.normal(size=(H, W, C)).astype(np.float32) for _ in range(S)]   # HWC for OpenCV
    ref = rng.normal(size=(H, W, C)).astype(np.float32)
    cost = np.empty((S, D, H, W), np.float32)

    def run():
        for s in range(S):
            chunks = [np.ascontiguousarray(feats[s][..., c:c + 4]) for c in range(0, C, 4)]
            for j in range(D):
                Hinv = np.linalg.inv(Hs[s, j])
                acc = None
                for k, ch in enumerate(chunks):
                    w = cv2.warpPerspective(ch, Hinv, (W, H), flags=cv2.INTER_LINEAR,
                                            borderMode=cv2.BORDER_CONSTANT)
                    p = np.einsum("hwc,hwc->hw", w, ref[..., 4 * k:4 * k + 4])
                    acc = p if acc is None else acc + p
                cost[s, j] = acc
    run()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.bench_warp", description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    cv2.setNumThreads(2)
    rows = []
    print(f"{'config':<22}{'GridSample+dot ms':>18}{'cv2 warp+dot ms':>17}{'ratio':>7}")
    for name, S, D, C, H, W in CONFIGS:
        g = time_gridsample(S, D, C, H, W, args.repeats) * 1000
        c = time_cv2(S, D, C, H, W, args.repeats) * 1000
        rows.append({"config": name, "sources": S, "planes": D, "channels": C, "h": H, "w": W,
                     "gridsample_ms": round(g, 2), "cv2_ms": round(c, 2)})
        print(f"{name:<22}{g:>18.1f}{c:>17.1f}{c / g:>7.2f}", flush=True)
    machine = machine_info()
    print(format_machine(machine))
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine, "threads": 2, "repeats": args.repeats, "rows": rows},
                                              indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
