"""Export a trained run to the shipped model folder: fp32 ONNX, int8 QDQ ONNX, manifest (issue 4).

    python -m models.package --run /work/runs/edge --data /work/train_data/synth --out models/edge

int8: onnxruntime static quantisation in QDQ format with uint8 activations and int8 per-channel
weights (the combination measured fastest here, DESIGN.md §4), calibrated on training scenes.
Only the 2D convolutions (encoders, cost-volume U-Net) are quantised: GridSample, the plane-
sweep geometry (8 bits would move sampled points by whole pixels) and the per-(pixel, plane)
MLPs over the cost volume stay fp32.

The manifest records the config, the input normalisation, every file's sha256 and size, the
graphs' inputs and outputs with shapes and units, the training run (seeds, steps, samples,
textures) and the measured figures; `edge_app.depth_model` checks the sha256 on load.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel

from edge_app.depth_model import MANIFEST, MANIFEST_FORMAT, MANIFEST_VERSION, sha256_file, sweep_inputs
from edge_app.machine import machine_info

from .data import RGB_MEAN, RGB_STD, TrainSet, load_sequence
from .export import export
from .network import CONFIGS, DoubleTake

# int8 calibration: the first CALIB_SCENES training rooms (seed order), CALIB_SAMPLES predict feeds.
# `models.train --real-val` calibrates the same way, so that its in-training int8 score is the
# packaged model's (with 2 rooms and 16 samples it had differed by .007 on 7-Scenes, 2026-12-25).
CALIB_SCENES, CALIB_SAMPLES = 6, 48

IO_DOC = {
    "encoder": {"inputs": {"rgb": "normalised RGB (x/255 - mean)/std, NCHW, input size"},
                "outputs": {"feats": "matching features at 1/4 of the input size"}},
    "predict": {"inputs": {
        "cur_rgb": "normalised RGB of the current frame, NCHW",
        "cur_feats": "encoder features of the current frame",
        "src_feats": "cached encoder features of the source keyframes (1,S,C,h,w)",
        "K_cv": "intrinsics at the 1/4 cost-volume size, pixels (pixel-centre convention)",
        "invK_cv": "inverse of K_cv",
        "src_T_cur": "source-from-current rigid transforms (1,S,4,4), metres, OpenCV axes",
        "world_R_cur": "rotation of world_T_cur (1,3,3)",
        "world_R_src": "rotations of world_T_src (1,S,3,3)",
        "hint_depth": "rendered hint depth at the output size, metres, 0 = no hint",
        "hint_conf": "hint confidence (TSDF voxel weight, 0..1) at the output size"},
        "outputs": {"log_depth": "natural log of depth in metres at the output size (1/2 of the input)"}},
}


def _io(session, doc: dict) -> dict:
    return {"inputs": [{"name": i.name, "shape": i.shape, "dtype": i.type, "meaning": doc["inputs"][i.name]}
                       for i in session.get_inputs()],
            "outputs": [{"name": o.name, "shape": o.shape, "dtype": o.type, "meaning": doc["outputs"][o.name]}
                        for o in session.get_outputs()]}


def calibration_feeds(encoder_path: Path, seqs, n_sources: int, n: int) -> list[dict]:
    """`n` predict-graph feeds from training sequences: real images, features from the fp32
    encoder, real geometry; half without a hint, half with the ground truth as a hint at mixed
    confidence (so the Hint MLP's ranges are seen)."""
    import onnxruntime as ort

    enc = ort.InferenceSession(str(encoder_path), providers=["CPUExecutionProvider"])
    ds = TrainSet(seqs, n_sources, augment=False)
    pick = np.linspace(0, len(ds) - 1, n).astype(int)
    rng = np.random.default_rng(0)
    feeds = []
    for k, j in enumerate(pick):
        s = ds[int(j)]
        cur = s["cur_rgb"][None].numpy()
        f_cur = enc.run(None, {"rgb": cur})[0]
        f_src = np.concatenate([enc.run(None, {"rgb": x[None].numpy()})[0] for x in s["src_rgb"]])[None]
        W, H = cur.shape[-1], cur.shape[-2]
        geo = sweep_inputs(s["K"].numpy(), s["world_T_cur"].numpy(), list(s["world_T_src"].numpy()), (W, H))
        gt = s["gt"][None].numpy()
        hint = gt if k % 2 else np.zeros_like(gt)
        conf = (rng.uniform(0.05, 1.0, gt.shape) * (hint > 0)).astype(np.float32)
        feeds.append({"cur_rgb": cur, "cur_feats": f_cur, "src_feats": f_src, **geo,
                      "hint_depth": hint.astype(np.float32), "hint_conf": conf})
    return feeds


def output_head_convs(model) -> list[str]:
    """Names of the convolutions nearest the graph outputs (walking back through other ops): the
    layers whose rounding moves the output directly."""
    producer = {o: n for n in model.graph.node for o in n.output}
    found, seen = [], set()
    todo = [o.name for o in model.graph.output]
    while todo:
        n = producer.get(todo.pop())
        if n is None or n.name in seen:
            continue
        seen.add(n.name)
        if n.op_type == "Conv":
            found.append(n.name)
        else:
            todo.extend(n.input)
    return found


def quantise(fp32_path: Path, int8_path: Path, feeds: list[dict], reduce_range: bool = True,
             keep_output_head: bool = True) -> dict:
    """Static QDQ int8 (uint8 activations, int8 per-channel weights) of one graph.
    `reduce_range`: weights in 7 bits, so that onnxruntime's uint8 x int8 kernels on CPUs without
    VNNI (AVX2 only) cannot saturate their 16-bit pair sums and every CPU should compute the same.
    `keep_output_head`: the convolutions that produce the outputs stay fp32. Measured on the
    step-3978 model (2026-12-17, AMD EPYC, AVX2, `edge-app eval int8`): mean |log int8 - log
    fp32| per keyframe .0115 (room 9000) / .0198 (7-Scenes dev) with 8-bit weights, .0083 / .0083
    with 7-bit ones and the heads in fp32, at the same predict time."""
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = int8_path.with_suffix(".pre.onnx")
    quant_pre_process(str(fp32_path), str(pre), skip_symbolic_shape=True)
    m = onnx.load(str(pre))
    weights = {i.name: len(i.dims) for i in m.graph.initializer}
    # quantise the 2D convolutions only: the per-(pixel, plane) MLPs (1x1x1 Conv3d, MatMul)
    # run on the whole cost volume, where quantising and dequantising the activations cost
    # more than int8 arithmetic saves (measured: int8 predict 1.25x fp32 with them quantised)
    keep_fp32 = [n.name for n in m.graph.node
                 if n.op_type == "MatMul" or (n.op_type == "Conv" and len(n.input) > 1 and weights.get(n.input[1]) == 5)]
    head = output_head_convs(m) if keep_output_head else []

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(feeds)

        def get_next(self):
            return next(self.it, None)

    quantize_static(str(pre), str(int8_path), Reader(), quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, per_channel=True,
                    op_types_to_quantize=["Conv"], nodes_to_exclude=keep_fp32 + head, reduce_range=reduce_range)
    pre.unlink()
    return {"kept_fp32": ["GridSample", "MatMul", "Conv3d (matching and Hint MLPs)", "all non-Conv ops"]
            + [f"output head {h}" for h in head], "reduce_range": reduce_range}


def quantisation_entry(qinfo: dict, calibration: dict) -> dict:
    """The manifest's "quantisation": settings, calibration and what stayed fp32 per graph."""
    rr = qinfo["predict"]["reduce_range"]
    return {"format": "QDQ", "activations": "uint8",
            "weights": "int8 per-channel" + (", 7-bit range (reduce_range)" if rr else ""), "reduce_range": rr,
            "calibration": calibration, "kept_fp32": qinfo["predict"]["kept_fp32"],
            "kept_fp32_encoder": qinfo["encoder"]["kept_fp32"]}


def time_session(path: Path, feeds: dict, runs: int = 15, threads: int = 2) -> float:
    """Median wall time (ms) of one graph on `threads` CPU threads."""
    import onnxruntime as ort

    from .bench_model import median_run_ms
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return median_run_ms(ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"]), feeds, runs)


def build_model_folder(net: DoubleTake, out: Path, calib_seqs: list, calib_samples: int = CALIB_SAMPLES,
                       training: dict | None = None, calib_info: dict | None = None) -> dict:
    """Export `net` (fp32 and int8) into `out` and write its manifest; returns the manifest."""
    import onnxruntime as ort

    cfg = net.cfg
    net.eval()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "_export"
    paths = export(net, tmp)
    files = {"fp32": {}, "int8": {}}
    for g in ("encoder", "predict"):
        dst = out / f"{g}.fp32.onnx"
        paths[g].replace(dst)
        files["fp32"][g] = dst
    tmp.rmdir()
    t0 = time.perf_counter()
    feeds = calibration_feeds(files["fp32"]["encoder"], calib_seqs, cfg.sources, calib_samples)
    enc_feeds = [{"rgb": f["cur_rgb"]} for f in feeds]
    qinfo = {}
    for g, fd in (("encoder", enc_feeds), ("predict", feeds)):
        dst = out / f"{g}.int8.onnx"
        qinfo[g] = quantise(files["fp32"][g], dst, fd)
        files["int8"][g] = dst
    print(f"quantised in {time.perf_counter() - t0:.0f} s")
    io = {g: _io(ort.InferenceSession(str(files["fp32"][g]), providers=["CPUExecutionProvider"]), IO_DOC[g])
          for g in ("encoder", "predict")}
    manifest = {
        "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "name": cfg.name,
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()},
        "input": {"rgb_mean": list(RGB_MEAN), "rgb_std": list(RGB_STD), "image_wh": list(cfg.image_wh),
                  "output_wh": [cfg.image_wh[0] // 2, cfg.image_wh[1] // 2], "colour_order": "RGB"},
        "files": {p: {g: {"path": f.name, "sha256": sha256_file(f), "bytes": f.stat().st_size}
                      for g, f in fs.items()} for p, fs in files.items()},
        "io": io,
        "quantisation": quantisation_entry(qinfo, {**(calib_info or {}), "samples": calib_samples}),
        "training": training or {},
        "metrics": {},
    }
    old = out / MANIFEST
    if old.is_file():
        manifest["metrics_previous_model"] = json.loads(old.read_text()).get("metrics", {})
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def run_network(run: Path, weights: str = "trained") -> tuple[DoubleTake, dict]:
    """(network, checkpoint) of a run folder's last.pt: its trained weights, or with "ema" the
    moving average that `models.train --ema` keeps beside them."""
    ck = torch.load(Path(run) / "last.pt", map_location="cpu", weights_only=False)
    net = DoubleTake(CONFIGS[ck["config"]])
    if weights == "trained":
        net.load_state_dict(ck["net"])
    elif weights == "ema":
        if "ema" not in ck or "ema_from" not in ck["state"]:
            raise SystemExit(f"{run}/last.pt has no weight average: train with `models.train --ema DECAY`")
        avg = AveragedModel(net, use_buffers=True)      # the wrapper `models.train` saved
        avg.load_state_dict(ck["ema"])
        net = avg.module
    else:
        raise ValueError(f"weights: 'trained' or 'ema', got {weights!r}")
    return net, ck


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="training run folder (last.pt)")
    ap.add_argument("--untrained", choices=sorted(CONFIGS), default=None,
                    help="package a randomly initialised network of this config instead (latency "
                         "benchmarks only, e.g. the paper-size model for `edge-app bench pipeline`)")
    ap.add_argument("--data", required=True, type=Path, help="synthetic root (calibration scenes)")
    ap.add_argument("--out", required=True, type=Path, help="model folder to write")
    ap.add_argument("--weights", choices=("trained", "ema"), default="trained",
                    help="the run's trained weights, or their moving average (a run with `models.train --ema`)")
    ap.add_argument("--calib-scenes", type=int, default=CALIB_SCENES, help="training scenes used for calibration")
    ap.add_argument("--calib-samples", type=int, default=CALIB_SAMPLES)
    a = ap.parse_args(argv)

    if a.untrained and a.weights != "trained":
        raise SystemExit("--weights ema needs --run (an untrained network has no weight average)")
    if a.untrained:
        torch.manual_seed(0)
        cfg = CONFIGS[a.untrained]
        net = DoubleTake(cfg)
        ck = {"state": {"step": 0, "samples_seen": 0, "hints": None, "train_seconds": 0}, "args": {}}
        a.run = Path("untrained")
    elif a.run is None:
        raise SystemExit("give --run (a training run folder) or --untrained CONFIG")
    else:
        net, ck = run_network(a.run, a.weights)
        cfg = net.cfg
    splits = json.loads((a.data / "splits.json").read_text())
    calib_seeds = splits["train"][:a.calib_scenes]
    seqs = [load_sequence(a.data / f"scene_{s:05d}", cfg.image_wh) for s in calib_seeds]
    args = ck.get("args", {})
    training = {"run": str(a.run), "steps": ck["state"]["step"], "samples_seen": ck["state"]["samples_seen"],
                "hint_stage_from_step": ck["state"]["hints"], "train_seeds": splits["train"],
                "val_seeds": splits["val"], "extra_sequences": args.get("extra", "[]"),
                "textures": "textures/permissive (no dtd10)", "lr": args.get("lr"),
                "batch": args.get("batch"), "train_seconds": round(ck["state"]["train_seconds"]),
                "hint_scenes": args.get("hint_scenes"), "train_only": args.get("train_only", "all"),
                "weights": "trained" if a.weights == "trained" else
                {"ema_decay": ck["ema_decay"], "ema_from_step": ck["state"]["ema_from"]}}
    if args.get("real_val") not in (None, "None"):
        # the run scored its checkpoints on this dataset (models.train --real-val): a checkpoint
        # chosen by that score was selected on it
        training["real_validation_dataset"] = args["real_val"]
    val_log = a.run / "val.jsonl"
    if val_log.is_file():        # the run's held-out validation, up to the packaged step
        recs = [json.loads(x) for x in val_log.read_text().splitlines() if x.strip()]
        training["validation"] = [r for r in recs if r["step"] <= ck["state"]["step"]]
    manifest = build_model_folder(net, a.out, seqs, a.calib_samples, training, {"scenes": calib_seeds})
    f = manifest["files"]
    lat = {}
    for prec in ("fp32", "int8"):
        enc_feed = {"rgb": np.zeros((1, 3, cfg.image_wh[1], cfg.image_wh[0]), np.float32)}
        pf = calibration_feeds(a.out / f[prec]["encoder"]["path"], seqs[:1], cfg.sources, 2)[1]
        lat[prec] = {"encoder_ms": time_session(a.out / f[prec]["encoder"]["path"], enc_feed),
                     "predict_ms": time_session(a.out / f[prec]["predict"]["path"], pf)}
    lat["int8_over_fp32_predict"] = lat["int8"]["predict_ms"] / lat["fp32"]["predict_ms"]
    lat["machine"] = machine_info()
    manifest["latency_ms_2_threads"] = lat
    (a.out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    print(json.dumps(lat, indent=1))
    print(f"wrote {a.out / MANIFEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
