"""Depth and mesh metrics of the benchmark protocol (DESIGN.md §3, "Depth metrics", "Mesh metrics").

Depth (one frame, `depth_metrics`): the prediction is resized with nearest-neighbour interpolation
to the ground truth's size; valid pixels have finite ground truth strictly inside
(`min_depth`, `max_depth`) = (0.5 m, 10 m); no scale alignment; everything in float64.

Invalid predictions: a prediction pixel that is <= 0, NaN or +-inf on a valid ground-truth pixel
is replaced by `INVALID_PRED_DEPTH_M` (1 mm) before scoring. Such pixels therefore count as
large errors (|g - p| ~ g, log error ~ log(g / 1 mm), never inside a delta threshold) and are
never silently dropped: a method cannot improve its score by leaving holes. Their number is
reported per frame as "invalid_pred_pixels".

Delta thresholds are strict (`max(g/p, p/g) < t`), compared in float64. Note that a prediction
of exactly 1.1 x ground truth gives a ratio that rounds to 1.1 or to its float neighbours, so
it may fall on either side of the 1.10 threshold pixel by pixel; no tolerance is added (the
published definition is used unchanged).

Mesh (`mesh_metrics`): points sampled uniformly on both surfaces, each point's distance to the
other surface (point-to-triangle; KD-tree nearest point where a side is a point cloud), distances
capped at `cap_m` (1 m) for accuracy/completion;
precision/recall = fractions of points closer than `threshold_m` (5 cm).
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Iterable, Optional

import cv2
import numpy as np

INVALID_PRED_DEPTH_M = 1e-3
DELTA_THRESHOLDS = (("a5", 1.05), ("a10", 1.10), ("a25", 1.25))
DEPTH_KEYS = ("abs_diff", "abs_rel", "sq_rel", "rmse", "log_rmse", "a5", "a10", "a25")
MESH_KEYS = ("acc", "comp", "chamfer", "prec", "recall", "fscore")
ASPECT_TOLERANCE = 0.02


def resize_nearest(pred_hw: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """`pred_hw` resized to `size_hw` (rows, cols) with cv2 INTER_NEAREST, as float64."""
    p = np.asarray(pred_hw, dtype=np.float64)
    h, w = int(size_hw[0]), int(size_hw[1])
    if p.shape == (h, w):
        return p
    return cv2.resize(p, (w, h), interpolation=cv2.INTER_NEAREST)


def sample_at_size(depth_hw: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """`depth_hw` nearest-sampled at the pixel centres of a `size_wh` grid (the convention the
    training targets and hints at the model's output size use), float32."""
    w, h = size_wh
    ys = ((np.arange(h) + 0.5) * depth_hw.shape[0] / h).astype(int)
    xs = ((np.arange(w) + 0.5) * depth_hw.shape[1] / w).astype(int)
    return np.asarray(depth_hw, np.float32)[ys][:, xs]


def scored_pixels(gt_hw: np.ndarray, pred_hw: np.ndarray, min_depth: float = 0.5,
                  max_depth: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """What a frame is scored on: (ground truth float64, prediction resized nearest to its size
    with non-finite or <= 0 values at valid pixels set to `INVALID_PRED_DEPTH_M`, valid mask,
    number of such invalid predictions). The one protocol of `depth_metrics` and
    `edge_app.error_parts`. Raises ValueError on shapes that cannot be compared."""
    gt = np.asarray(gt_hw, dtype=np.float64)
    pred = np.asarray(pred_hw)
    if gt.ndim != 2 or pred.ndim != 2:
        raise ValueError(f"depth maps must be 2-D, got ground truth {gt.shape} and prediction {pred.shape}")
    if gt.size == 0 or pred.size == 0:
        raise ValueError(f"empty depth map: ground truth {gt.shape}, prediction {pred.shape}")
    gh, gw = gt.shape
    ph, pw = pred.shape
    if abs(gw / gh - pw / ph) > ASPECT_TOLERANCE * (gw / gh):
        raise ValueError(f"prediction {pw}x{ph} does not share the aspect ratio of the ground truth "
                         f"{gw}x{gh}; cannot resize it to the ground truth's size")
    p_full = resize_nearest(pred, gt.shape)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(gt) & (gt > min_depth) & (gt < max_depth)
        bad = valid & ~(np.isfinite(p_full) & (p_full > 0))
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        p_full = np.where(bad, INVALID_PRED_DEPTH_M, p_full)
    return gt, p_full, valid, n_bad


def depth_metrics(gt_hw: np.ndarray, pred_hw: np.ndarray, min_depth: float = 0.5,
                  max_depth: float = 10.0) -> Optional[dict]:
    """Depth metrics of one frame, or None when the ground truth has no valid pixel.

    `gt_hw`, `pred_hw`: 2-D arrays in metres (any float dtype, any prediction size with the same
    aspect ratio as the ground truth within 2 %). Returns floats (metres; a5/a10/a25 in percent
    0-100), the ints "valid_pixels" and "invalid_pred_pixels" (see module docstring) and
    "scale_pred_over_gt", the median ratio of prediction to ground truth (a diagnostic).
    """
    gt, p_full, valid, n_bad = scored_pixels(gt_hw, pred_hw, min_depth, max_depth)
    n = int(np.count_nonzero(valid))
    if n == 0:
        return None
    g = gt[valid]
    p = p_full[valid]

    diff = g - p
    ratio = np.maximum(g / p, p / g)
    out = {
        "abs_diff": float(np.mean(np.abs(diff))),
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff * diff / g)),
        "rmse": float(math.sqrt(np.mean(diff * diff))),
        "log_rmse": float(math.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
    }
    for key, thr in DELTA_THRESHOLDS:
        out[key] = float(100.0 * np.count_nonzero(ratio < thr) / n)
    out["valid_pixels"] = n
    out["invalid_pred_pixels"] = n_bad
    # a diagnostic beside the protocol's metrics (which stay unaligned): median prediction /
    # ground truth tells a frame whose depth is off in scale (e.g. a weak cost volume falling
    # back to the training rooms' prior) from one that is off in shape
    out["scale_pred_over_gt"] = float(np.median(p / g))
    return out


def mean_metrics(per_frame: Iterable[dict]) -> dict:
    """Mean over frames of every numeric key (each frame weighs the same, whatever its number of
    valid pixels), plus "frames" = the number of frames. A "frame_id" key is ignored."""
    frames = [f for f in per_frame]
    out: dict = {}
    if not frames:
        return {"frames": 0}
    keys = [k for k in frames[0] if k != "frame_id"]
    for k in keys:
        vals = []
        for f in frames:
            if k not in f:
                raise ValueError(f"mean_metrics: key {k!r} missing in some frames")
            vals.append(f[k])
        if all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
               for v in vals):
            out[k] = float(np.mean(np.asarray(vals, dtype=np.float64)))
    out["frames"] = len(frames)
    return out


# ---------------------------------------------------------------- mesh metrics

def _load_geometry(geom, what: str):
    """An open3d TriangleMesh or PointCloud from a path or object, checked to be non-empty
    and finite (a PLY with vertices only is a point cloud)."""
    import open3d as o3d

    name = what
    if isinstance(geom, (str, os.PathLike)):
        path = Path(geom)
        name = f"{what} {path}"
        if not path.is_file():
            raise ValueError(f"{name}: mesh file missing")
        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles) == 0:
            pcd = o3d.io.read_point_cloud(str(path))
            if len(pcd.points) == 0:
                raise ValueError(f"{name}: unreadable or empty mesh (no triangles, no points)")
            geom = pcd
        else:
            geom = mesh
    if isinstance(geom, o3d.geometry.TriangleMesh):
        if len(geom.triangles) == 0 or len(geom.vertices) == 0:
            raise ValueError(f"{name}: empty mesh (no triangles)")
        if not np.all(np.isfinite(np.asarray(geom.vertices))):
            raise ValueError(f"{name}: mesh has non-finite vertices")
        return geom
    if isinstance(geom, o3d.geometry.PointCloud):
        if len(geom.points) == 0:
            raise ValueError(f"{name}: empty point cloud")
        if not np.all(np.isfinite(np.asarray(geom.points))):
            raise ValueError(f"{name}: point cloud has non-finite points")
        return geom
    raise TypeError(f"{what}: expected a path, open3d TriangleMesh or PointCloud, "
                    f"got {type(geom).__name__}")


def _sample(geom, n_points: int, what: str) -> np.ndarray:
    """N,3 points: uniform samples on a mesh's surface, a point cloud's points as they are."""
    import open3d as o3d
    if isinstance(geom, o3d.geometry.TriangleMesh):
        pcd = geom.sample_points_uniformly(number_of_points=int(n_points))
        if len(pcd.points) == 0:
            raise ValueError(f"{what}: mesh has zero surface area, nothing to sample")
        return np.asarray(pcd.points)
    return np.asarray(geom.points)


def _distances(pts_n3: np.ndarray, target) -> np.ndarray:
    """Distance of each point to the target: to its surface for a mesh (exact point-to-triangle,
    Open3D's RaycastingScene), to the nearest point for a point cloud (KD-tree). Point-to-point
    distances against a sampled mesh would measure the sampling spacing (~4 cm for a room at
    100k points), not the geometry."""
    import open3d as o3d
    if isinstance(target, o3d.geometry.TriangleMesh):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(target))
        q = o3d.core.Tensor(np.ascontiguousarray(pts_n3, dtype=np.float32))
        return scene.compute_distance(q).numpy().astype(np.float64)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_n3))
    return np.asarray(src.compute_point_cloud_distance(target), dtype=np.float64)


def mesh_metrics(pred, ref, n_points: int = 200_000, threshold_m: float = 0.05,
                 cap_m: float = 1.0, seed: int = 0) -> dict:
    """Accuracy, completion, chamfer (metres) and precision, recall, F-score (fractions 0-1) of
    a predicted surface against a reference one.

    `pred`, `ref`: mesh file paths (anything open3d reads: PLY, OBJ, ...) or open3d
    TriangleMesh / PointCloud objects. `n_points` points are sampled uniformly on each mesh
    (open3d's RNG seeded with `seed`; pred first); a point cloud is used as it is. Each point's
    distance is to the other side's surface (point-to-triangle) or, for a point cloud, to its
    nearest point; capped at `cap_m` for accuracy and completion.
    """
    import open3d as o3d

    if n_points <= 0:
        raise ValueError(f"n_points must be positive, got {n_points}")
    o3d.utility.random.seed(int(seed))
    pred_g = _load_geometry(pred, "predicted")
    ref_g = _load_geometry(ref, "reference")
    d_pred = _distances(_sample(pred_g, n_points, "predicted"), ref_g)
    d_ref = _distances(_sample(ref_g, n_points, "reference"), pred_g)
    acc = float(np.mean(np.minimum(d_pred, cap_m)))
    comp = float(np.mean(np.minimum(d_ref, cap_m)))
    prec = float(np.mean(d_pred < threshold_m))
    recall = float(np.mean(d_ref < threshold_m))
    fscore = 0.0 if prec + recall == 0 else 2.0 * prec * recall / (prec + recall)
    return {"acc": acc, "comp": comp, "chamfer": (acc + comp) / 2.0,
            "prec": prec, "recall": recall, "fscore": float(fscore)}
