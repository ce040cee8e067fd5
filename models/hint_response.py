"""What a Hint MLP has learnt, read from its 217 weights alone (issue 4).

The Hint MLP maps [matching score, |hint depth - plane depth| (metres), confidence] at every
pixel and plane to the cost the U-Net reads (DESIGN.md §3; no hint = [score, -1, 0]). Two
figures per confidence say whether it uses a hint as the paper intends:

- **score weight**: how much the cost still follows the matching score where there is a hint,
  relative to no hint (d cost / d score at the hint's plane over the same without a hint;
  1 = unchanged, 0 = the hint has replaced matching);
- **pull at d**: cost(plane d metres from the hint) - cost(the hint's plane), in units of the
  no-hint score slope, i.e. the change of matching score that moves the cost as much. 0 means
  the hint's depth is ignored; a model that trusts a confident hint has a large |pull|.

Both are taken at matching score 0 with steps of +-1 (the MLP is piecewise linear, so they
depend on where they are read). That needs no data, so every checkpoint can be checked in a
second. What a score unit is worth comes from `--scores DATASET`: the matching scores the fp32
predict graph computes on a dataset's keyframes (their spread over the planes of a pixel, the
step between neighbouring planes, and the lead of the ground-truth plane over the pixel's
median, whose sign says that a higher score means a better match). `edge-app eval hints`
measures the effect on depth, which is what counts.

    python -m models.hint_response --model models/edge --scores ../shared/data/icl-nuim-livingroom1
    python -m models.hint_response --checkpoint RUN/last.pt --json out.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from edge_app.depth_model import DEFAULT_MODEL_DIR, load_manifest, verified_path

LEAKY_SLOPE = 0.2       # nn.LeakyReLU(0.2) between the layers of network.DoubleTake.hint_mlp
LAYERS = ("hint_mlp.0", "hint_mlp.2", "hint_mlp.4")
DEFAULT_CONFIDENCES = (0.05, 0.1, 0.25, 0.5, 1.0)
DEFAULT_MISSES_M = (0.1, 0.25, 0.5, 1.0)

Layers = list[tuple[np.ndarray, np.ndarray]]        # (weight (out, in), bias (out,)) per layer


def _layers_from(named: dict, prefix: str, source: str) -> Layers:
    out = []
    for layer in LAYERS:
        w, b = named.get(f"{prefix}{layer}.weight"), named.get(f"{prefix}{layer}.bias")
        if w is None or b is None:
            raise ValueError(f"{source} has no Hint MLP layer '{prefix}{layer}' (weight and bias): "
                             "not a DoubleTake network of this project")
        w = np.asarray(w, np.float64)
        out.append((w.reshape(w.shape[0], w.shape[1]), np.asarray(b, np.float64)))
    if out[0][0].shape[1] != 3 or out[-1][0].shape[0] != 1:
        raise ValueError(f"{source}: the Hint MLP maps {out[0][0].shape[1]} inputs to {out[-1][0].shape[0]} "
                         "outputs, expected 3 -> 1")
    return out


def layers_from_onnx(path) -> Layers:
    """The Hint MLP of an exported fp32 predict graph (initialisers `net.hint_mlp.*`)."""
    import onnx
    from onnx import numpy_helper
    model = onnx.load(str(path))
    named = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    return _layers_from(named, "net.", str(path))


def layers_from_state_dict(state: dict, source: str = "state dict") -> Layers:
    """The Hint MLP of a DoubleTake state dict (torch tensors or arrays)."""
    named = {k: (v.detach().cpu().numpy() if hasattr(v, "detach") else v) for k, v in state.items()}
    return _layers_from(named, "", source)


def layers_from_checkpoint(path) -> Layers:
    """The Hint MLP of a `models.train` checkpoint (`last.pt`, `hints_step*_net.pt`)."""
    import torch
    state = torch.load(str(path), map_location="cpu", weights_only=False)
    return layers_from_state_dict(state.get("net", state), str(path))


def evaluate(layers: Layers, x_n3: np.ndarray) -> np.ndarray:
    """Cost for N inputs [score, |hint - plane| m (-1 = no hint), confidence] -> (N,)."""
    h = np.asarray(x_n3, np.float64)
    for i, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if i < len(layers) - 1:
            h = np.where(h > 0, h, LEAKY_SLOPE * h)
    return h[:, 0]


def response(layers: Layers, confidences: Sequence[float] = DEFAULT_CONFIDENCES,
             misses_m: Sequence[float] = DEFAULT_MISSES_M, score: float = 0.0, step: float = 1.0) -> dict:
    """{"no_hint_slope": d cost / d score without a hint, "rows": [{"confidence", "score_weight",
    "pull": {miss_m: score units}}]} at matching score `score`, slopes over +-`step`."""
    f = lambda s, d, c: float(evaluate(layers, np.array([[s, d, c]]))[0])
    slope0 = (f(score + step, -1.0, 0.0) - f(score - step, -1.0, 0.0)) / (2 * step)
    if abs(slope0) < 1e-9:
        raise ValueError("the Hint MLP ignores the matching score without a hint (slope 0): nothing to compare with")
    rows = []
    for c in confidences:
        slope = (f(score + step, 0.0, c) - f(score - step, 0.0, c)) / (2 * step)
        at_hint = f(score, 0.0, c)
        rows.append({"confidence": float(c), "score_weight": slope / slope0,
                     "pull": {float(d): (f(score, d, c) - at_hint) / abs(slope0) for d in misses_m}})
    return {"no_hint_slope": slope0, "score": score, "rows": rows}


def summary(layers: Layers) -> dict:
    """The few figures `models.train` logs at every validation."""
    res = response(layers, confidences=(0.05, 0.5), misses_m=(0.5,))
    return {f"c{r['confidence']:g}": {"score_weight": round(r["score_weight"], 4),
                                      "pull_0.5m": round(r["pull"][0.5], 4)} for r in res["rows"]}


def _expose_scores(predict_path) -> tuple[bytes, str]:
    """The fp32 predict graph with the Hint MLP's score input as a second output."""
    import onnx
    model = onnx.load(str(predict_path))
    producer = {o: n for n in model.graph.node for o in n.output}
    first = [n for n in model.graph.node if n.op_type == "Conv" and "net.hint_mlp.0.weight" in n.input]
    cat = producer.get(first[0].input[0]) if first else None
    if cat is None or cat.op_type != "Concat":
        raise ValueError(f"{predict_path}: cannot find the Hint MLP's input in the graph")
    name = cat.input[0]                   # [score, |hint - plane|, confidence]: the score
    model.graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    return model.SerializeToString(), name


def score_spread(dataset, model_dir=None, frames=None, progress=None) -> dict:
    """Medians over a dataset's keyframes (pixels with ground truth, no hint) of the matching
    score's per-pixel spread over planes (95th - 5th percentile), its mean step between
    neighbouring planes, and the score of the plane nearest the ground truth minus the pixel's
    median score."""
    import onnxruntime as ort
    from edge_app.datasets import open_sequence
    from edge_app.depth_model import DepthModel
    from edge_app.hint_probe import _at_output, keyframes_with_sources
    model = DepthModel(model_dir or DEFAULT_MODEL_DIR, precision="fp32")
    graph, score_name = _expose_scores(verified_path(model.dir, model.manifest["files"]["fp32"]["predict"]))
    sess = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
    cfg = model.manifest["config"]
    log_planes = np.linspace(np.log(cfg["min_depth_m"]), np.log(cfg["max_depth_m"]), cfg["planes"])
    spread, step, lead, n = [], [], [], 0
    for f, prep, feats, T, src_feats, src_poses in keyframes_with_sources(
            open_sequence(dataset), model, frames, progress, desc="matching scores"):
        score_dhw = sess.run([score_name], model.predict_feeds(prep, feats, src_feats, T, src_poses))[0][0, 0]
        D, h, w = score_dhw.shape
        gt_hw = _at_output(f.depth_hw, (w, h))
        ok = gt_hw > 0
        if not ok.any():
            continue
        s_dn = score_dhw.reshape(D, -1)[:, ok.ravel()].astype(np.float64)
        k = np.abs(np.log(gt_hw[ok])[:, None] - log_planes[None]).argmin(1)
        spread.append(np.percentile(s_dn, 95, 0) - np.percentile(s_dn, 5, 0))
        step.append(np.abs(np.diff(s_dn, axis=0)).mean(0))
        lead.append(s_dn[k, np.arange(s_dn.shape[1])] - np.median(s_dn, 0))
        n += 1
    if not n:
        raise ValueError(f"{dataset}: no keyframe with sources and ground truth")
    med = lambda parts: float(np.median(np.concatenate(parts)))
    return {"dataset": str(dataset), "keyframes": n, "spread_p95_p5": med(spread),
            "neighbour_step": med(step), "gt_plane_lead": med(lead)}


def format_response(res: dict, name: str = "") -> str:
    misses = list(res["rows"][0]["pull"])
    head = f"{'confidence':>10s} {'score weight':>12s} " + " ".join(f"{f'pull {d:g} m':>10s}" for d in misses)
    lines = [f"Hint MLP {name}: no-hint d cost / d score = {res['no_hint_slope']:+.4f} (at score {res['score']:g}); "
             "pull in score units", head, "-" * len(head)]
    for r in res["rows"]:
        lines.append(f"{r['confidence']:10g} {r['score_weight']:12.3f} "
                     + " ".join(f"{r['pull'][d]:+10.3f}" for d in misses))
    sc = res.get("scores")
    if sc:
        lines.append(f"matching scores on {sc['keyframes']} keyframes of {sc['dataset']} (medians): spread over "
                     f"planes {sc['spread_p95_p5']:.3f}, step between neighbouring planes {sc['neighbour_step']:.3f}, "
                     f"ground-truth plane {sc['gt_plane_lead']:+.3f} above the pixel's median")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--model", type=Path, help="model folder with predict.fp32.onnx (default: models/edge)")
    src.add_argument("--onnx", type=Path, help="an fp32 predict graph")
    src.add_argument("--checkpoint", type=Path, help="a models.train checkpoint")
    ap.add_argument("--confidences", default=",".join(f"{c:g}" for c in DEFAULT_CONFIDENCES))
    ap.add_argument("--misses", default=",".join(f"{d:g}" for d in DEFAULT_MISSES_M),
                    help="comma-separated distances from the hint, metres")
    ap.add_argument("--scores", type=Path, metavar="DATASET",
                    help="also measure the matching scores on this dataset (needs --model or the default model)")
    ap.add_argument("--frames", type=int, help="with --scores: only the first N frames")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if a.scores is not None and (a.checkpoint is not None or a.onnx is not None):
        ap.error("--scores runs a model folder's graphs: use it with --model (or no source option)")
    try:
        confs = [float(x) for x in a.confidences.split(",")]
        misses = [float(x) for x in a.misses.split(",")]
    except ValueError:
        ap.error("--confidences and --misses take comma-separated numbers")
    if any(not 0 <= c <= 1 for c in confs) or any(d < 0 for d in misses):
        ap.error("confidences must be in [0, 1] and misses >= 0 metres")
    try:
        if a.checkpoint is not None:
            layers, name = layers_from_checkpoint(a.checkpoint), str(a.checkpoint)
        else:
            if a.onnx is not None:
                if not a.onnx.is_file():
                    raise ValueError(f"{a.onnx}: no such file")
                path = a.onnx
            else:
                model_dir = a.model or DEFAULT_MODEL_DIR
                path = verified_path(model_dir, load_manifest(model_dir)["files"]["fp32"]["predict"])
            layers, name = layers_from_onnx(path), str(path)
        res = response(layers, confs, misses)
        if a.scores is not None:
            from tqdm import tqdm
            res["scores"] = score_spread(a.scores, a.model, a.frames, progress=tqdm)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_response(res, name))
    if a.json is not None:
        a.json.write_text(json.dumps({"source": name, **res}, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
