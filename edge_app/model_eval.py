"""Score the depth model through the pipeline on a dataset with ground truth, one run per mode.

Each mode is a full `run_session` (the same code and metrics as `edge-app run`) into a scratch
folder: DVMVS keyframes, past-only sources except offline's second pass, every predicted keyframe
scored at the ground truth's resolution. `revisit` uses the map that the `incremental` run of the
same call stored (a second visit along the same path, in the same world frame: no
relocalisation), so it must come after it.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Optional

from .depth_model import DepthModel
from .machine import machine_info
from .map_store import MapStore
from .metrics import mean_metrics
from .run import run_session

ORDER = ("no-hint", "incremental", "revisit", "offline")


def evaluate_modes(seq, model: DepthModel, modes, progress=None, frames=None, out_dir=None,
                   hint_band_px: int = 0, refine_poses: Optional[str] = None,
                   map_scale: bool = False, hint_min_confidence: Optional[float] = None) -> list[dict]:
    """[{"mode", "mean" (metrics), "per_keyframe" (metrics with frame_id), "per_keyframe_ms"
    (median), "stages_ms", "hint_coverage", "keyframes"}] in the order of `modes`.
    `hint_band_px`: the hint renderer's silhouette band (`TsdfMap.render`; 0 = the paper's).
    `refine_poses`: "pnp" or "epipolar" to check and refine the source poses (`run_session`).
    `map_scale`: scale each hinted prediction to its hint (`run_session`, `edge_app.map_scale`).
    `hint_min_confidence`: incremental mode's hint threshold (`run_session`; None: DESIGN.md's 0.025)."""
    from sim.camera import SimulatedCamera

    modes = list(modes)
    if "revisit" in modes and ("incremental" not in modes or modes.index("incremental") > modes.index("revisit")):
        raise ValueError("revisit is scored on the map of this call's incremental run: list incremental before it")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(out_dir) if out_dir else Path(tmp)
        store = MapStore(root / "maps")
        res = []
        for mode in modes:
            s = run_session(SimulatedCamera(seq, stop=frames), model, mode, "eval", root / mode, store,
                            ground_truth=seq, progress=progress, log=lambda *a: None, relocalise=False,
                            hint_band_px=hint_band_px, refine_poses=refine_poses, map_scale=map_scale,
                            hint_min_confidence=hint_min_confidence)
            res.append({"mode": mode, "mean": s["metrics"], "per_keyframe": s["per_frame_metrics"],
                        "keyframes": s["predicted"],
                        "per_keyframe_ms": s["per_keyframe_ms"]["median"], "stages_ms": s["stages_ms"],
                        "hint_coverage": s.get("hint_coverage_mean", 0.0),
                        **({"source_poses": s["source_poses"]} if "source_poses" in s else {}),
                        **({"map_scale": s["map_scale"]} if "map_scale" in s else {})})
    return res


def split_by_keyframes(results: list[dict], parts: dict) -> list[dict]:
    """Each mode's mean metrics over the keyframes of each part, e.g. {"agreeing": ids, "flagged":
    ids} from `edge-app eval consistency`: [{"mode", name: metrics, ...}]; keyframes in no part
    are left out, and a part without keyframes has {"frames": 0}."""
    sets = {name: {str(i) for i in ids} for name, ids in parts.items()}
    return [{"mode": r["mode"], **{name: mean_metrics([m for m in r["per_keyframe"] if str(m["frame_id"]) in ids])
                                   for name, ids in sets.items()}} for r in results]


def format_split_table(split: list[dict]) -> str:
    """Abs Rel and mean median scale per mode over the parts of `split_by_keyframes`, with the
    number of keyframes in each."""
    names = [k for k in split[0] if k != "mode"]
    head = f"{'mode':12s} " + " ".join(f"{n + ' ' + k:>18s}" for n in names for k in ("Abs Rel", "scale", "kf"))
    lines = [head, "-" * len(head)]
    for r in split:
        cells = []
        for n in names:
            m = r[n]
            cells += ([f"{m['abs_rel']:18.4f}", f"{m['scale_pred_over_gt']:18.3f}"] if m["frames"]
                      else [f"{'-':>18s}"] * 2) + [f"{m['frames']:18d}"]
        lines.append(f"{r['mode']:12s} " + " ".join(cells))
    return "\n".join(lines)


def compare_precisions(seq, model_dir, frames=None, threads: int = 2, progress=None) -> dict:
    """How far the int8 graphs' depth is from the fp32 graphs' on this CPU: per DVMVS keyframe
    (past-only sources, each precision with its own encoder features, as at run time) the mean
    and the mean absolute difference of log depth (natural log, metres), over a dataset's
    keyframes with ground truth (which is not used). int8 kernels differ between CPUs; this is
    the check to run on a new one."""
    import numpy as np
    from .hint_probe import keyframes_with_sources
    logs = {}
    for prec in ("fp32", "int8"):
        model = DepthModel(model_dir, prec, threads=threads)
        logs[prec] = {f.frame_id: np.log(model.predict(prep, feats, sf, T, sp)) for f, prep, feats, T, sf, sp
                      in keyframes_with_sources(seq, model, frames, progress, desc=prec)}
    ids = [i for i in logs["fp32"] if i in logs["int8"]]
    if not ids:
        raise ValueError("no keyframe with sources and ground truth to compare")
    rows = [{"frame_id": i, "mean_abs_dlog": float(np.abs(logs["int8"][i] - logs["fp32"][i]).mean()),
             "mean_dlog": float((logs["int8"][i] - logs["fp32"][i]).mean())} for i in ids]
    worst = max(rows, key=lambda r: r["mean_abs_dlog"])
    return {"model": str(model_dir), "machine": machine_info(), "keyframes": len(rows), "per_keyframe": rows,
            "mean_abs_dlog": float(np.mean([r["mean_abs_dlog"] for r in rows])),
            "mean_dlog": float(np.mean([r["mean_dlog"] for r in rows])),
            "worst": {"frame_id": worst["frame_id"], "mean_abs_dlog": worst["mean_abs_dlog"]}}


def format_precisions(res: dict) -> str:
    from .machine import format_machine
    w = res["worst"]
    return "\n".join([
        f"int8 vs fp32 depth of {res['model']} on {res['keyframes']} keyframes (log depth, per keyframe):",
        f"  mean |log int8 - log fp32|  {res['mean_abs_dlog']:.4f}  (worst keyframe {w['frame_id']}: {w['mean_abs_dlog']:.4f})",
        f"  mean  log int8 - log fp32   {res['mean_dlog']:+.4f}  (int8 about {100 * res['mean_dlog']:+.2f} % farther; "
        "negative = nearer)",
        format_machine(res["machine"])])


def record_in_manifest(model_dir, name: str, precision: str, results: list[dict], dataset: str) -> str:
    """Write `results` into the model folder's manifest as metrics["<name>_<precision>"] (the
    manifest's sha256 entries cover the ONNX files only, so this does not invalidate them)."""
    import datetime
    import json
    import re
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", name):
        raise ValueError(f"metrics name must be 1-64 letters, digits, '_' or '-', got {name!r}")
    path = Path(model_dir) / "manifest.json"
    manifest = json.loads(path.read_text())
    key = f"{name}_{precision}"
    metrics = manifest.setdefault("metrics", {})
    metrics["measured"] = (f"{datetime.date.today().isoformat()}, `edge-app eval model --record` (DVMVS keyframes, "
                           "past-only sources except offline pass 2, metrics at the ground truth's resolution)")
    metrics[key] = {"dataset": dataset, "machine": machine_info(), **{
        r["mode"]: {**{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r["mean"].items()},
                    "ms_per_keyframe": round(r["per_keyframe_ms"], 1), "hint_coverage": round(r["hint_coverage"], 3)}
        for r in results}}
    a, b = metrics.get(f"{name}_int8"), metrics.get(f"{name}_fp32")
    if a and b:     # both precisions recorded: the int8 change of Abs Rel per mode (%)
        metrics[f"{name}_int8_vs_fp32_abs_rel_change_pct"] = {
            m: round(100 * (a[m]["abs_rel"] / b[m]["abs_rel"] - 1), 2)
            for m in a if m in ORDER and m in b}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.replace(path)
    return key


def format_modes_table(results: list[dict], title: str | None = None) -> str:
    """One row per mode: Abs Diff, Abs Rel, Sq Rel, δ<1.05, δ<1.25, hint coverage, ms/keyframe."""
    head = f"{'mode':12s} {'Abs Diff':>9s} {'Abs Rel':>8s} {'Sq Rel':>8s} {'δ<1.05':>7s} {'δ<1.25':>7s} " \
           f"{'hint cov':>8s} {'ms/kf':>7s} {'frames':>6s}"
    lines = ([title] if title else []) + [head, "-" * len(head)]
    for r in results:
        m = r["mean"]
        lines.append(f"{r['mode']:12s} {m['abs_diff']:9.4f} {m['abs_rel']:8.4f} {m['sq_rel']:8.4f} {m['a5']:7.2f} "
                     f"{m['a25']:7.2f} {r['hint_coverage']:8.2f} {r['per_keyframe_ms']:7.1f} {m['frames']:6d}")
    return "\n".join(lines)
