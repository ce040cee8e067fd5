"""Scoring a folder of depth predictions against a dataset's ground truth (DESIGN.md §3).

Prediction folder: one file per predicted frame, named by the frame id of the sequence,
    `<frame_id>.npy`  float32 metres HxW (NaN / <= 0 = no prediction), or
    `<frame_id>.png`  uint16 millimetres HxW (0 = no prediction).
The id is written without padding ("38.npy"); zero-padded names ("000038.npy") are accepted.
Other files (intrinsics.json, ...) are ignored. Pixels without a prediction are scored as a
prediction of 1 mm (see edge_app.metrics), never dropped.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .depth_io import FrameReadError, read_depth_png
from .metrics import DEPTH_KEYS, MESH_KEYS, depth_metrics, mean_metrics

_PRED_NAME = re.compile(r"^(\d+)\.(npy|png)$", re.IGNORECASE)


def find_predictions(pred_dir: Union[str, os.PathLike]) -> dict[int, Path]:
    """Frame id -> prediction file for every `<id>.npy` / `<id>.png` in `pred_dir` (sorted by id).

    Raises FileNotFoundError for a missing folder, NotADirectoryError for a file, and ValueError
    naming both files when two files give the same id (38.npy and 38.png, or 38.npy and 038.npy).
    """
    d = Path(pred_dir)
    if not d.exists():
        raise FileNotFoundError(f"{d}: prediction folder does not exist")
    if not d.is_dir():
        raise NotADirectoryError(f"{d}: not a folder (expected a folder of <frame_id>.npy/.png predictions)")
    found: dict[int, Path] = {}
    for p in sorted(d.iterdir()):
        m = _PRED_NAME.match(p.name)
        if not m or not p.is_file():
            continue
        fid = int(m.group(1))
        if fid in found:
            raise ValueError(f"{d}: two predictions for frame {fid}: {found[fid].name} and {p.name} "
                             f"(keep one)")
        found[fid] = p
    return dict(sorted(found.items()))


def load_prediction(path: Union[str, os.PathLike]) -> np.ndarray:
    """A prediction file as float32 metres HxW (.npy float, or .png uint16 millimetres).

    NaN and values <= 0 are kept as they are (scored as invalid predictions). Raises
    FrameReadError naming the file for a missing/undecodable file or a wrong shape/dtype.
    """
    p = Path(path)
    if not p.is_file():
        raise FrameReadError(f"{p}: prediction file missing")
    suffix = p.suffix.lower()
    if suffix == ".png":
        return read_depth_png(p)
    if suffix != ".npy":
        raise FrameReadError(f"{p}: unsupported prediction format (expected .npy or .png)")
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise FrameReadError(f"{p}: cannot read .npy prediction ({e})") from None
    if not isinstance(arr, np.ndarray):
        raise FrameReadError(f"{p}: expected a single array, got {type(arr).__name__}")
    if arr.ndim != 2:
        raise FrameReadError(f"{p}: prediction must be a 2-D HxW depth map in metres, got shape "
                             f"{arr.shape} (squeeze batch/channel axes before saving)")
    if arr.size == 0:
        raise FrameReadError(f"{p}: empty prediction, shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise FrameReadError(f"{p}: .npy prediction must be float metres, got dtype {arr.dtype} "
                             f"(save millimetres as a uint16 .png instead)")
    return arr.astype(np.float32, copy=False)


def _list_ids(ids, n: int = 8) -> str:
    ids = list(ids)
    s = ", ".join(str(i) for i in ids[:n])
    return s + (f", ... ({len(ids)} in all)" if len(ids) > n else "")


def evaluate_depth(sequence, pred_dir: Union[str, os.PathLike], progress: bool = True,
                   parts: bool = False) -> dict:
    """Score every prediction in `pred_dir` against `sequence`'s ground-truth depth.

    `sequence`: a SequenceReader (or a dataset folder, opened with open_sequence).
    Returns {"mean": mean_metrics(per_frame) (with "frames"), "per_frame": [{"frame_id", ...}],
    "skipped": [{"frame_id", "reason"}]}, with `parts` also "parts": where the error lies
    (`edge_app.error_parts.pool_parts`). Frames whose ground truth is missing or has no valid
    pixel are skipped and listed. Raises ValueError when the folder holds no prediction, when a
    prediction's id is not a frame of the sequence, or when no frame could be scored.
    """
    from .datasets import SequenceReader, open_sequence

    if not isinstance(sequence, SequenceReader):
        sequence = open_sequence(sequence)
    preds = find_predictions(pred_dir)
    if not preds:
        raise ValueError(f"{pred_dir}: no predictions (<frame_id>.npy or <frame_id>.png) found")
    index = {fid: i for i, fid in enumerate(sequence.frame_ids())}
    unknown = [fid for fid in preds if fid not in index]
    if unknown:
        raise ValueError(f"{pred_dir}: predictions for frame ids not in {sequence.path}: "
                         f"{_list_ids(unknown)}")

    from tqdm import tqdm

    from .error_parts import frame_error_parts, pool_parts

    per_frame, skipped, split = [], [], []
    for fid, path in tqdm(preds.items(), total=len(preds), disable=not progress,
                          desc="depth eval", unit="frame"):
        frame = sequence.read(index[fid])
        if frame.depth_hw is None:
            skipped.append({"frame_id": fid, "reason": "no ground-truth depth"})
            continue
        pred = load_prediction(path)
        try:
            m = depth_metrics(frame.depth_hw, pred)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        if m is None:
            skipped.append({"frame_id": fid, "reason": "no valid ground-truth pixel in (0.5, 10) m"})
            continue
        per_frame.append({"frame_id": fid, **m})
        if parts:
            split.append(frame_error_parts(frame.depth_hw, pred, frame.rgb_hw3))
    if not per_frame:
        raise ValueError(f"{pred_dir}: none of the {len(preds)} predicted frames has valid "
                         f"ground-truth depth in {sequence.path} (skipped: {_list_ids(s['frame_id'] for s in skipped)})")
    return {"mean": mean_metrics(per_frame), "per_frame": per_frame, "skipped": skipped,
            **({"parts": pool_parts(split)} if parts else {})}


def depth_result_to_json(result: dict) -> dict:
    """The JSON the CLI writes: the mean metrics at top level, "frames", "per_frame", and
    "skipped_frames" (list of {"frame_id", "reason"})."""
    mean = result["mean"]
    out = {k: float(mean[k]) for k in DEPTH_KEYS if k in mean}
    out["frames"] = int(mean.get("frames", len(result.get("per_frame", []))))
    out["per_frame"] = [dict(f) for f in result.get("per_frame", [])]
    out["skipped_frames"] = [dict(s) for s in result.get("skipped", [])]
    if "parts" in result:
        out["parts"] = result["parts"]
    return out


def _table(cols: list[tuple[str, str]], title: Optional[str]) -> str:
    widths = [max(len(h), len(v)) for h, v in cols]
    head = "  ".join(h.rjust(w) for (h, _), w in zip(cols, widths))
    vals = "  ".join(v.rjust(w) for (_, v), w in zip(cols, widths))
    lines = [title] if title else []
    lines += [head, "-" * len(head), vals]
    return "\n".join(lines)


def _fmt(d: dict, key: str, spec: str) -> str:
    v = d.get(key)
    if v is None:
        return "n/a"
    try:
        return format(float(v), spec)
    except (TypeError, ValueError):
        return str(v)


def format_depth_table(mean: dict, title: Optional[str] = None) -> str:
    """Aligned text table of mean depth metrics (errors 4 decimals, metres; δ in % 2 decimals)."""
    cols = [("Abs Diff", _fmt(mean, "abs_diff", ".4f")), ("Abs Rel", _fmt(mean, "abs_rel", ".4f")),
            ("Sq Rel", _fmt(mean, "sq_rel", ".4f")), ("RMSE", _fmt(mean, "rmse", ".4f")),
            ("log RMSE", _fmt(mean, "log_rmse", ".4f")), ("δ<1.05", _fmt(mean, "a5", ".2f")),
            ("δ<1.10", _fmt(mean, "a10", ".2f")), ("δ<1.25", _fmt(mean, "a25", ".2f")),
            ("frames", str(mean.get("frames", "n/a")))]
    return _table(cols, title)


def format_mesh_table(m: dict, title: Optional[str] = None) -> str:
    """Aligned text table of mesh metrics (distances in metres, precision/recall/F as 0-1)."""
    names = {"acc": "Acc (m)", "comp": "Comp (m)", "chamfer": "Chamfer (m)", "prec": "Prec",
             "recall": "Recall", "fscore": "F-score"}
    cols = [(names[k], _fmt(m, k, ".4f")) for k in MESH_KEYS]
    return _table(cols, title)
