"""Revisits with unaligned poses against revisits with aligned poses (issue 6), end to end.

    edge-app eval revisit --dataset ../shared/data/7scenes-redkitchen-seq01-dev

1. Frames [0, split) in incremental mode build the location's map from predicted depth (the
   product's own first visit).
2. Frames [split, end) in revisit mode with the poses as they are (the map's world frame,
   `relocalise=False`): the aligned baseline.
3. The same frames again, `trials` times, with every pose premultiplied by a random rigid
   `session_T_map` (up to 180 deg about gravity, any axis up to 30 deg, up to 3 m: what a new
   capture session's VIO origin does), relocalising first (`run_session`'s default).

Reports per trial whether an alignment was accepted, its error against the true transform
(cm / deg), the keyframes and seconds to acceptance, and the Abs Rel of the revisit, next to
the aligned baseline's; the goal is the unaligned Abs Rel within 5 % of the aligned one.
Each run scores every predicted keyframe at the ground truth's resolution.
"""
from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from .bench_reloc import gravity_up, random_session_T
from .depth_model import DepthModel
from .geometry import invert_T
from .map_store import CURRENT, LOCK, MapStore
from .relocalise import alignment_error
from .run import run_session
from .visual_reloc import LANDMARKS_FILE

LOCATION = "revisit-eval"


def moved_frames(frames: list, session_T_map: np.ndarray) -> list:
    """Copies of `frames` with every valid pose premultiplied by `session_T_map` (the images
    are shared, not copied: each trial reuses the frames decoded once)."""
    return [dataclasses.replace(f, world_T_cam=session_T_map @ np.asarray(f.world_T_cam, np.float64))
            if f.has_valid_pose else f for f in frames]


def evaluate_revisits(seq, model: DepthModel, split: int = 100, trials: int = 10, seed: int = 0,
                      log=print, out_dir=None) -> dict:
    """See the module docstring. Returns {"map": first visit, "aligned": {...}, "trials": [...],
    "summary": {...}}; Abs Rel values are the mean over the revisit's predicted keyframes."""
    n = len(seq)
    if not 0 < split < n:
        raise ValueError(f"split must be inside the sequence (1..{n - 1}), got {split}")
    first_frames = [seq.read(i) for i in range(split)]      # decoded once for all runs
    revisit_frames = [seq.read(i) for i in range(split, n)]
    up = gravity_up([f.world_T_cam for f in first_frames if f.has_valid_pose])
    revisit_poses = [f.world_T_cam for f in revisit_frames if f.has_valid_pose]
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(out_dir) if out_dir else Path(tmp)
        store = MapStore(root / "maps")
        if store.exists(LOCATION):
            store.delete(LOCATION)
        quiet = lambda *a: None  # noqa: E731
        t0 = time.perf_counter()
        first = run_session(first_frames, model, "incremental", LOCATION, root / "first", store,
                            ground_truth=seq, log=quiet)
        log(f"first visit (frames 0-{split - 1}): {first['predicted']} keyframes, Abs Rel "
            f"{first['metrics']['abs_rel']:.4f}, map {first['tsdf_blocks']} blocks ({time.perf_counter() - t0:.0f} s)")
        base_gen = store.info(LOCATION)["generation"]
        # each revisit starts from the first visit's map and landmarks: keep their files and put
        # them back after every run
        folder = store.folder(LOCATION)
        pristine = {p.name: p.read_bytes() for p in (folder / CURRENT, folder / LANDMARKS_FILE) if p.exists()}

        def restore():
            for p in folder.iterdir():
                if p.is_file() and p.name not in (*pristine, LOCK):
                    p.unlink()
            for name, data in pristine.items():
                (folder / name).write_bytes(data)

        aligned = run_session(revisit_frames, model, "revisit", LOCATION, root / "aligned", store,
                              ground_truth=seq, log=quiet, relocalise=False)
        restore()
        log(f"aligned revisit (frames {split}-{n - 1}): Abs Rel {aligned['metrics']['abs_rel']:.4f}, "
            f"{aligned['predicted']} keyframes, {aligned['per_keyframe_ms']['median']:.1f} ms/kf")
        rows = []
        for k in range(trials):
            s_T_m = random_session_T(rng, up)
            t0 = time.perf_counter()
            r = run_session(moved_frames(revisit_frames, s_T_m), model, "revisit", LOCATION, root / f"trial{k}", store,
                            ground_truth=seq, log=quiet)
            wall = time.perf_counter() - t0
            rel = r["relocalisation"]
            row = {"trial": k, "accepted": rel["accepted"], "keyframes_to_accept": rel["keyframes_to_accept"],
                   "wall_s_to_accept": rel["wall_s_to_accept"], "registration_s": rel["compute_s"],
                   "attempts": rel["attempts"], "method": rel["method"], "last_reason": rel["last_reason"],
                   "abs_rel": r["metrics"]["abs_rel"], "keyframes": r["predicted"],
                   "hint_coverage": r.get("hint_coverage_mean", 0.0), "wall_s": round(wall, 1),
                   "map_saved": bool(r["map"])}
            if rel["accepted"]:
                # error measured at the revisit's camera centres (session frame), where hints are used
                centres = np.asarray([(s_T_m @ p)[:3, 3] for p in revisit_poses])
                shift_m, rot_deg = alignment_error(np.asarray(rel["map_T_session"]), invert_T(s_T_m), centres)
                row.update(error_cm=round(100 * shift_m, 2), error_deg=round(rot_deg, 3))
            rows.append(row)
            restore()
            log(f"trial {k + 1}/{trials}: " + (f"accepted at keyframe {row['keyframes_to_accept']} after "
                f"{row['wall_s_to_accept']:.1f} s, error {row.get('error_cm')} cm / {row.get('error_deg')} deg"
                if row["accepted"] else f"refused ({row['last_reason'][:90]})")
                + f"; Abs Rel {row['abs_rel']:.4f} ({wall:.0f} s)")
        if store.info(LOCATION)["generation"] != base_gen:
            raise RuntimeError("eval revisit: the first visit's map was not restored between runs")
    acc = [r for r in rows if r["accepted"]]
    good = [r for r in acc if r["error_cm"] <= 5 and r["error_deg"] <= 2]
    ratio = [r["abs_rel"] / aligned["metrics"]["abs_rel"] for r in rows]
    summary = {"trials": trials, "accepted": len(acc), "within_5cm_2deg": len(good),
               "aligned_abs_rel": aligned["metrics"]["abs_rel"],
               "unaligned_abs_rel_median": float(np.median([r["abs_rel"] for r in rows])) if rows else None,
               "unaligned_over_aligned_median": float(np.median(ratio)) if rows else None,
               "within_5pct_of_aligned": int(sum(abs(q - 1) <= 0.05 for q in ratio)),
               "accepted_within_5pct_of_aligned": int(sum(abs(r["abs_rel"] / aligned["metrics"]["abs_rel"] - 1) <= 0.05
                                                          for r in acc)),
               "wall_s_to_accept_median": float(np.median([r["wall_s_to_accept"] for r in acc])) if acc else None,
               "keyframes_to_accept_median": float(np.median([r["keyframes_to_accept"] for r in acc])) if acc else None}
    return {"dataset": str(seq.path), "split": split, "model": model.model_id,
            "map": {"keyframes": first["predicted"], "abs_rel": first["metrics"]["abs_rel"],
                    "blocks": first["tsdf_blocks"]},
            "aligned": {"abs_rel": aligned["metrics"]["abs_rel"], "keyframes": aligned["predicted"],
                        "metrics": aligned["metrics"]},
            "trial_rows": rows, "summary": summary}


def format_revisits(r: dict) -> str:
    s = r["summary"]
    head = f"{'trial':>5s} {'accepted':>8s} {'kf':>4s} {'s':>6s} {'err cm':>7s} {'err deg':>7s} {'Abs Rel':>8s} {'vs aligned':>10s}"
    lines = [f"revisits of {r['dataset']} from frame {r['split']} (model {r['model']})",
             f"aligned poses: Abs Rel {s['aligned_abs_rel']:.4f}", head, "-" * len(head)]
    for t in r["trial_rows"]:
        lines.append(f"{t['trial']:5d} {'yes' if t['accepted'] else 'no':>8s} "
                     f"{t['keyframes_to_accept'] if t['accepted'] else '-':>4} "
                     f"{'%.1f' % t['wall_s_to_accept'] if t['accepted'] else '-':>6s} "
                     f"{'%.2f' % t['error_cm'] if t['accepted'] else '-':>7s} "
                     f"{'%.3f' % t['error_deg'] if t['accepted'] else '-':>7s} "
                     f"{t['abs_rel']:8.4f} {t['abs_rel'] / s['aligned_abs_rel']:10.3f}")
    lines.append(f"accepted {s['accepted']}/{s['trials']}, within 5 cm / 2 deg {s['within_5cm_2deg']}; "
                 f"Abs Rel within 5 % of aligned in {s['within_5pct_of_aligned']}/{s['trials']} "
                 f"({s['accepted_within_5pct_of_aligned']} of them aligned)")
    return "\n".join(lines)
