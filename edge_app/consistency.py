"""Do a dataset's poses, images and ground-truth depth agree? (issue 4)

For every DVMVS keyframe and each of its runtime sources (past-only, the pipeline's rule), the
current image is warped into the source through the ground-truth depth times s and the relative
pose, and compared with the source image (normalised cross-correlation of blurred grey values
over the pixels that land inside it). The s with the best match is the depth a perfect multi-view
method would find from those images and poses. Where the data agree it is close to 1; where the
pose or the colour frame's timing is off, it is not, and a network that reads its cost volume
correctly is "wrong" there by that factor against the ground truth.

Why: on the 7-Scenes dev frames three of the 15 keyframes carry most of the model's error
(predictions 1.36-1.44x too far), and this separates a model fault from a data fault there.
Written here (numpy and OpenCV's remap) because no library scores a depth hypothesis
photometrically against posed images.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import cv2
import numpy as np

from .frame import scale_K
from .keyframes import KeyframeBuffer, posed_frames

DEFAULT_SCALES = tuple(float(s) for s in np.exp(np.linspace(np.log(0.6), np.log(1.6), 41)))
# a keyframe is flagged when its sources agree on a depth this far (relative) from the truth
FLAG_RATIO = 1.1
WORK_WIDTH = 320          # larger images are compared at this width (speed; 1 px blur)


def _work_wh(rgb_hw3: np.ndarray) -> tuple[int, int]:
    H, W = rgb_hw3.shape[:2]
    return (W, H) if W <= WORK_WIDTH else (WORK_WIDTH, round(H * WORK_WIDTH / W))


def _K_and_depth(f, wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """K and ground-truth depth (metres, 0 = none; nearest) of a frame at the work size."""
    H, W = f.rgb_hw3.shape[:2]
    return (scale_K(f.K_33, (W, H), wh),
            cv2.resize(np.nan_to_num(f.depth_hw).astype(np.float32), wh, interpolation=cv2.INTER_NEAREST))


def _grey(rgb_hw3: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    g = cv2.cvtColor(cv2.resize(rgb_hw3, wh, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    return cv2.GaussianBlur(g.astype(np.float32), (0, 0), 1.0)


def match_scores(cur_grey_hw: np.ndarray, src_grey_hw: np.ndarray, depth_hw: np.ndarray, K_33: np.ndarray,
                 src_T_cur: np.ndarray, scales: Sequence[float]) -> np.ndarray:
    """NCC (-1..1, NaN with too few pixels) of the current image against the source image
    sampled where each pixel lands with depth x s, for each s. depth_hw: metres at the images'
    size, 0 = none; K_33 for that size; src_T_cur: 4x4 (OpenCV axes)."""
    h, w = depth_hw.shape
    ys, xs = np.nonzero(depth_hw > 0)
    rays = np.linalg.inv(K_33) @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)
    a_all = cur_grey_hw[ys, xs]
    out = np.full(len(scales), np.nan)
    for k, s in enumerate(scales):
        q = src_T_cur[:3, :3] @ (rays * (depth_hw[ys, xs] * s)) + src_T_cur[:3, 3:4]
        uvw = K_33 @ q
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
        ok = (q[2] > 0.05) & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
        if ok.sum() < 500:
            continue
        # remap wants a 2D map with sides under 32767: the points as rows of 1000
        n = int(ok.sum())
        m = -(-n // 1000) * 1000
        mu, mv = np.zeros(m, np.float32), np.zeros(m, np.float32)
        mu[:n], mv[:n] = u[ok], v[ok]
        b = cv2.remap(src_grey_hw, mu.reshape(-1, 1000), mv.reshape(-1, 1000), cv2.INTER_LINEAR).reshape(-1)[:n]
        a = a_all[ok]
        a, b = a - a.mean(), b - b.mean()
        den = float(np.sqrt((a * a).sum() * (b * b).sum()))
        out[k] = float((a * b).sum() / den) if den > 0 else np.nan
    return out


def _checked_scales(scales: Sequence[float]) -> np.ndarray:
    scales = np.asarray(scales, np.float64)
    if scales.ndim != 1 or len(scales) < 3 or (scales <= 0).any() or not (scales.min() < 1 < scales.max()):
        raise ValueError("scales must be at least three positive factors on both sides of 1")
    return scales


def check_consistency(seq, n_sources: int = 4, scales: Sequence[float] = DEFAULT_SCALES,
                      frames: Optional[int] = None, progress: Optional[Callable] = None) -> dict:
    """{"keyframes": [{frame_id, best_scale (median over sources), flagged, sources: [{frame_id,
    baseline_m, best_scale, ncc_at_1, ncc_best}]}], "flagged": [frame_id, ...], "geometry_abs_rel",
    ...} for a dataset with ground-truth depth (the first `frames` frames if given).
    geometry_abs_rel = mean |best_scale - 1|: the Abs Rel of the ground truth scaled per keyframe
    to what its images agree on."""
    scales = _checked_scales(scales)
    i1 = int(np.argmin(np.abs(np.log(scales))))
    buf = KeyframeBuffer()
    rows = []
    for f, T in posed_frames(seq, buf, frames, progress, "consistency"):
        is_kf = buf.is_keyframe(T)
        if not is_kf and not buf.needs_padding(n_sources):
            continue
        wh = _work_wh(f.rgb_hw3)
        item = (f.frame_id, _grey(f.rgb_hw3, wh))
        if not is_kf:
            buf.pad(T, item, n_sources)
            continue
        sources = buf.take(f.frame_id, T, item, n_sources)
        if not sources or f.depth_hw is None:
            continue
        K, depth = _K_and_depth(f, wh)
        per_src, seen = [], set()
        for src_T, (src_id, src_grey) in sources:
            if src_id in seen:          # padding repeats sources
                continue
            seen.add(src_id)
            src_T_cur = np.linalg.inv(src_T) @ T
            sc = match_scores(item[1], src_grey, depth, K, src_T_cur, scales)
            if np.isnan(sc).all():
                continue
            k = int(np.nanargmax(sc))
            per_src.append({"frame_id": src_id, "baseline_m": float(np.linalg.norm(src_T_cur[:3, 3])),
                            "best_scale": float(scales[k]), "ncc_at_1": float(sc[i1]), "ncc_best": float(sc[k])})
        if not per_src:
            continue
        best = float(np.median([s["best_scale"] for s in per_src]))
        rows.append({"frame_id": f.frame_id, "best_scale": best,
                     "flagged": bool(abs(np.log(best)) > np.log(FLAG_RATIO)), "sources": per_src})
    if not rows:
        raise ValueError("no keyframe with sources and valid ground truth to check")
    # Abs Rel of the ground truth times each keyframe's best scale: what an estimate that is exact
    # up to the depth its images agree on would score
    geometry_abs_rel = float(np.mean([abs(r["best_scale"] - 1.0) for r in rows]))
    return {"keyframes": rows, "flagged": [r["frame_id"] for r in rows if r["flagged"]],
            "geometry_abs_rel": geometry_abs_rel,
            "scale_range": [float(scales.min()), float(scales.max())], "flag_ratio": FLAG_RATIO}


def pairwise_scales(seq, scales: Sequence[float] = DEFAULT_SCALES, frames: Optional[int] = None,
                    max_baseline_m: float = 1.5, progress: Optional[Callable] = None) -> dict:
    """{"frame_ids": [...], "best_scale": rows x cols (row = the keyframe warped with its ground
    truth, column = the keyframe it is compared with; None on the diagonal, beyond
    `max_baseline_m` or with too little overlap), "ncc_best": the same for the NCC} over every
    DVMVS keyframe with ground truth. Where one keyframe's best scale is far from 1 for some
    columns and near 1 for others, its pose disagrees with those frames' poses (the relative
    pose is wrong), not with its own depth."""
    scales = _checked_scales(scales)
    buf = KeyframeBuffer()
    kfs = []
    for f, T in posed_frames(seq, buf, frames, progress, "keyframes"):
        if not buf.offer(f.frame_id, T) or f.depth_hw is None:
            continue
        wh = _work_wh(f.rgb_hw3)
        K, depth = _K_and_depth(f, wh)
        kfs.append((f.frame_id, T, _grey(f.rgb_hw3, wh), depth, K))
    if len(kfs) < 2:
        raise ValueError("fewer than two keyframes with ground truth: nothing to compare")
    best = [[None] * len(kfs) for _ in kfs]
    ncc = [[None] * len(kfs) for _ in kfs]
    for a, (_, T_a, grey_a, depth_a, K_a) in enumerate(kfs):
        for b, (_, T_b, grey_b, _, _) in enumerate(kfs):
            b_T_a = np.linalg.inv(T_b) @ T_a
            if a == b or np.linalg.norm(b_T_a[:3, 3]) > max_baseline_m:
                continue
            sc = match_scores(grey_a, grey_b, depth_a, K_a, b_T_a, scales)
            if not np.isnan(sc).all():
                k = int(np.nanargmax(sc))
                best[a][b], ncc[a][b] = float(scales[k]), float(sc[k])
    return {"frame_ids": [k[0] for k in kfs], "best_scale": best, "ncc_best": ncc,
            "scale_range": [float(scales.min()), float(scales.max())], "max_baseline_m": max_baseline_m}


def format_pairs_table(res: dict) -> str:
    """The best-scale matrix as text, rows = keyframe warped, columns = keyframe compared with."""
    ids = [str(i) for i in res["frame_ids"]]
    w = max(5, max(len(i) for i in ids))
    lines = [f"best depth scale per keyframe pair (row warped with its ground truth into column; "
             f"- = same frame, over {res['max_baseline_m']:g} m apart or too little overlap)",
             " " * w + " " + " ".join(i.rjust(w) for i in ids)]
    for i, row in zip(ids, res["best_scale"]):
        lines.append(i.rjust(w) + " " + " ".join(("-" if v is None else f"{v:.2f}").rjust(w) for v in row))
    return "\n".join(lines)


def pairs_image(res: dict, cell_px: int = 36) -> np.ndarray:
    """The best-scale matrix as a BGR picture: green where a pair agrees (scale 1), red where the
    row's depth must be scaled up to match, blue down, grey where not compared; frame ids on the
    axes and each cell's value."""
    ids = [str(i) for i in res["frame_ids"]]
    n, margin = len(ids), 48
    lo, hi = np.log(res["scale_range"][0]), np.log(res["scale_range"][1])
    img = np.full((margin + n * cell_px, margin + n * cell_px, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for a in range(n):
        for b in range(n):
            v = res["best_scale"][a][b]
            y0, x0 = margin + a * cell_px, margin + b * cell_px
            if v is None:
                colour = (200, 200, 200)
            else:
                t = float(np.clip(np.log(v) / (hi if v >= 1 else lo), 0, 1))        # 0 at 1, 1 at the range's ends
                colour = (0, 200, 0) if t == 0 else ((0, int(200 * (1 - t)), int(255 * t)) if v > 1
                                                     else (int(255 * t), int(200 * (1 - t)), 0))
            cv2.rectangle(img, (x0, y0), (x0 + cell_px - 2, y0 + cell_px - 2), colour, -1)
            if v is not None:
                cv2.putText(img, f"{v:.2f}", (x0 + 2, y0 + cell_px // 2 + 4), font, 0.33, (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(img, ids[a], (2, margin + a * cell_px + cell_px // 2 + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, ids[a], (margin + a * cell_px + 2, margin - 8), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def format_consistency_table(res: dict) -> str:
    """One row per keyframe: the depth scale its sources' images agree on, per source."""
    lo, hi = res["scale_range"]
    head = f"{'keyframe':>8s} {'scale':>6s}  sources (frame: baseline m, best scale, NCC at 1 / at best)"
    lines = [f"depth scale at which the images best agree with the ground truth and poses "
             f"(searched {lo:g}-{hi:g}; flagged: off by more than x{res['flag_ratio']:g})", head, "-" * len(head)]
    for r in res["keyframes"]:
        src = "  ".join(f"{s['frame_id']}: {s['baseline_m']:.2f}, {s['best_scale']:.2f}, "
                        f"{s['ncc_at_1']:.2f}/{s['ncc_best']:.2f}" for s in r["sources"])
        lines.append(f"{str(r['frame_id']):>8s} {r['best_scale']:6.2f}{' *' if r['flagged'] else '  '} {src}")
    lines.append(f"{len(res['flagged'])} of {len(res['keyframes'])} keyframes flagged: {res['flagged']}")
    lines.append(f"Abs Rel of the ground truth x each keyframe's best scale (an estimate exact up to what its "
                 f"images agree on): {res['geometry_abs_rel']:.4f}")
    return "\n".join(lines)
