"""Quantise a model folder's int8 graphs again from its fp32 graphs, without the training
checkpoint (issue 4).

    python -m models.requantise --model models/edge --data DIR [--no-reduce-range]

Why: onnxruntime's uint8 x int8 convolution kernels on x86 CPUs without VNNI (AVX2 only) add
products in pairs into 16 bits, which can saturate with 8-bit weights; VNNI adds into 32 bits.
The same int8 file then computes different depth on different CPUs: the shipped step-3978
int8 model scored Abs Rel +0.38 % against fp32 on the 7-Scenes dev frames on the machine that
recorded it, +2.3 % on an AMD EPYC with AVX2 only (2026-12-17). With 7-bit weights
(`reduce_range`, the default here and in `models.package`) a pair cannot saturate, so every
x86 CPU should compute the same integers (measured on AVX2 only); the convolutions that produce
each graph's output stay fp32 (see `models.package.quantise`). Calibration is that of
`models.package` (the first `--calib-scenes` training rooms of DIR). The manifest gets the new files' sha256 and sizes, the quantisation settings and the
latency on this machine; int8 metrics measured with the old files move to
`metrics_previous_int8` and have to be recorded again (`edge-app eval model --record NAME`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from edge_app.depth_model import MANIFEST, load_manifest, sha256_file, verified_path
from edge_app.machine import machine_info

from .data import load_sequence
from .package import calibration_feeds, quantisation_entry, quantise, time_session


def requantise(model_dir: Path, data: Path, calib_scenes: int = 6, calib_samples: int = 48,
               reduce_range: bool = True, log=print) -> dict:
    """Rewrite `model_dir`'s int8 graphs and manifest; returns the manifest."""
    model_dir = Path(model_dir)
    manifest = load_manifest(model_dir)
    fp32 = {g: verified_path(model_dir, e) for g, e in manifest["files"]["fp32"].items()}
    splits_path = Path(data) / "splits.json"
    if not splits_path.is_file():
        raise ValueError(f"{data}: no splits.json (render the rooms with `python -m models.scenes --root {data}`)")
    seeds = json.loads(splits_path.read_text())["train"][:calib_scenes]
    if len(seeds) < calib_scenes:
        raise ValueError(f"{data}: {len(seeds)} training rooms, calibration wants {calib_scenes}")
    wh = tuple(manifest["config"]["image_wh"])
    seqs = [load_sequence(Path(data) / f"scene_{s:05d}", wh) for s in seeds]
    feeds = calibration_feeds(fp32["encoder"], seqs, int(manifest["config"]["sources"]), calib_samples)
    qinfo = {}
    for g, fd in (("encoder", [{"rgb": f["cur_rgb"]} for f in feeds]), ("predict", feeds)):
        dst = model_dir / f"{g}.int8.onnx"
        tmp = dst.with_suffix(".new.onnx")
        qinfo[g] = quantise(fp32[g], tmp, fd, reduce_range=reduce_range)
        tmp.replace(dst)
        manifest["files"]["int8"][g] = {"path": dst.name, "sha256": sha256_file(dst), "bytes": dst.stat().st_size}
        log(f"{dst.name}: {dst.stat().st_size / 1e6:.2f} MB")
    manifest["quantisation"] = {**quantisation_entry(qinfo, {"scenes": seeds, "samples": calib_samples}),
                                "requantised_from_fp32": True}
    metrics = manifest.get("metrics", {})
    stale = {k: metrics.pop(k) for k in [k for k in metrics if "int8" in k]}
    if stale:
        manifest["metrics_previous_int8"] = stale
        log(f"moved {sorted(stale)} to metrics_previous_int8: record them again with `edge-app eval model --record`")
    pf = feeds[1]
    enc_feed = {"rgb": feeds[0]["cur_rgb"]}
    lat = {p: {"encoder_ms": time_session(model_dir / manifest["files"][p]["encoder"]["path"], enc_feed),
               "predict_ms": time_session(model_dir / manifest["files"][p]["predict"]["path"], pf)}
           for p in ("fp32", "int8")}
    lat["int8_over_fp32_predict"] = lat["int8"]["predict_ms"] / lat["fp32"]["predict_ms"]
    lat["machine"] = machine_info()
    manifest["latency_ms_2_threads"] = lat
    tmp = model_dir / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.replace(model_dir / MANIFEST)
    log(json.dumps(lat, indent=1))
    return manifest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path(__file__).parent / "edge", help="model folder to rewrite")
    ap.add_argument("--data", required=True, type=Path, help="synthetic root (calibration rooms)")
    ap.add_argument("--calib-scenes", type=int, default=6)
    ap.add_argument("--calib-samples", type=int, default=48)
    ap.add_argument("--no-reduce-range", dest="reduce_range", action="store_false",
                    help="8-bit weights (saturates on CPUs without VNNI)")
    a = ap.parse_args(argv)
    try:
        requantise(a.model, a.data, a.calib_scenes, a.calib_samples, a.reduce_range)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {a.model / MANIFEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
