"""Revisit relocalisation through the whole pipeline, on synthetic revisits (issue 6): what the
visual aligner's thresholds (`visual_reloc.VisualConfig`) rest on.

    python -m edge_app.bench_visual --seeds 1-16 [--kitchen ../shared/data/7scenes-...] --json OUT

Per room: a first visit (path 0, 60 frames, incremental, the shipped model) builds the map
and landmarks; a second path through the same room (path 1, 40 frames) is revisited with every
pose moved by a fixed unknown transform, relocalising first. `--kitchen` adds the 7-Scenes dev
sequence (frames 0-99, then 100-199). Every candidate the landmarks propose is recorded with
its check against the stored map's surfaces (agree, behind) and its true error, so correct
(within 5 cm / 2 deg) and wrong candidates can be told apart; the table also says which
aligner accepted and whether the accepted transform was right.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from .bench_reloc import MAX_R_ERR_DEG, MAX_T_ERR_M
from .eval_revisit import moved_frames
from .geometry import rotation_about
from .map_store import MapStore
from .relocalise import alignment_error
from .run import run_session


def _seeds(spec: str) -> list[int]:
    out = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def session_T_map_fixed() -> np.ndarray:
    """The transform every benchmark revisit is moved by: 120 deg about z, 20 deg tilt, 2.3 m."""
    T = np.eye(4)
    T[:3, :3] = rotation_about(np.array([0, 0, 1.0]), np.radians(120)) @ rotation_about(
        np.array([1.0, 0.3, 0]) / np.linalg.norm([1.0, 0.3, 0]), np.radians(20))
    T[:3, 3] = [1.2, -1.5, 1.3]
    return T


def revisit_case(name: str, first_frames, revisit_frames, model, root: Path, log=print) -> dict:
    """First visit, then the moved revisit; every visual candidate's verification (from the
    revisit's attempt log) with its true error."""
    S = session_T_map_fixed()
    store = MapStore(root / f"maps_{name}")
    quiet = lambda *a: None  # noqa: E731
    run_session(first_frames, model, "incremental", "loc", root / f"{name}_first", store, log=quiet)
    t0 = time.perf_counter()
    r = run_session(moved_frames(revisit_frames, S), model, "revisit", "loc", root / f"{name}_revisit", store,
                    log=quiet)
    wall = time.perf_counter() - t0
    centres = np.array([(S @ f.world_T_cam)[:3, 3] for f in revisit_frames if f.has_valid_pose])
    cands = []
    rel = r["relocalisation"]
    for v in (a for a in rel["attempt_log"] if a["kind"] == "visual" and a["inliers"] >= 30):
        e_m, e_deg = alignment_error(np.asarray(v["map_T_session"]), np.linalg.inv(S), centres)
        cands.append({"keyframes": v["keyframes"], "inliers": v["inliers"], "agreeing_frames": v["agreeing_frames"],
                      "agree": round(v["visible_agree"], 3), "behind": round(v["see_through"], 3),
                      "samples": v["surface_samples"], "ratio": round(v["surface_ratio"], 3),
                      "thickness_m": round(v["inlier_thickness_m"], 3), "accepted": v["accepted"],
                      "error_cm": round(100 * e_m, 1), "error_deg": round(e_deg, 2),
                      "correct": bool(e_m <= MAX_T_ERR_M and e_deg <= MAX_R_ERR_DEG)})
    row = {"case": name, "accepted": rel["accepted"], "method": rel["method"],
           "wall_s_to_accept": rel["wall_s_to_accept"], "wall_s": round(wall, 1), "candidates": cands}
    if rel["accepted"]:
        e_m, e_deg = alignment_error(np.asarray(rel["map_T_session"]), np.linalg.inv(S), centres)
        row.update(error_cm=round(100 * e_m, 1), error_deg=round(e_deg, 2),
                   correct=bool(e_m <= MAX_T_ERR_M and e_deg <= MAX_R_ERR_DEG))
    log(f"{name}: " + (f"{rel['method']} accepted after {rel['wall_s_to_accept']:.1f} s, error {row['error_cm']} cm "
                       f"/ {row['error_deg']} deg ({'right' if row['correct'] else 'WRONG'})" if rel["accepted"]
                       else f"refused ({rel['last_reason'][:100]})")
        + "; candidates: " + ", ".join(f"agree {c['agree']:.2f} behind {c['behind']:.2f} ratio {c['ratio']:.2f} "
                                       f"thick {c['thickness_m']:.3f} n {c['samples']} "
                                       f"{'ok' if c['correct'] else 'wrong'}" for c in cands))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1-16", help="synthetic rooms, e.g. 1-16 or 2,6,11")
    ap.add_argument("--kitchen", default=None, help="also the 7-Scenes dev sequence at this path")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from sim.scene import generate_scene
    from .datasets import open_sequence
    from .depth_model import DepthModel
    model = DepthModel(threads=a.threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        if a.kitchen:
            seq = open_sequence(a.kitchen)
            rows.append(revisit_case("7scenes", [seq.read(i) for i in range(100)],
                                     [seq.read(i) for i in range(100, len(seq))], model, root))
        for seed in _seeds(a.seeds):
            for v, n in ((0, 60), (1, 40)):
                generate_scene(root / f"room{seed}_{v}", seed, n, size_wh=(256, 192), fps=10, progress=False,
                               path_variant=v)
            a_seq, b_seq = open_sequence(root / f"room{seed}_0"), open_sequence(root / f"room{seed}_1")
            rows.append(revisit_case(f"room{seed}", [a_seq.read(i) for i in range(len(a_seq))],
                                     [b_seq.read(i) for i in range(len(b_seq))], model, root))
    acc = [r for r in rows if r["accepted"]]
    cands = [c for r in rows for c in r["candidates"]]
    summary = {"cases": len(rows), "accepted": len(acc), "accepted_right": sum(r["correct"] for r in acc),
               "accepted_wrong": sum(not r["correct"] for r in acc),
               "by_method": {m: sum(r["method"] == m for r in acc) for m in ("visual", "geometry", "marker")},
               "candidates_right_agree": sorted(c["agree"] for c in cands if c["correct"]),
               "candidates_wrong_agree": sorted(c["agree"] for c in cands if not c["correct"])}
    print(f"\n{'case':<10} {'accepted':>8} {'method':>9} {'err cm':>7} {'err deg':>8} {'right':>6} {'s':>6}")
    for r in rows:
        print(f"{r['case']:<10} {('yes' if r['accepted'] else 'no'):>8} {str(r['method'] or '-'):>9} "
              f"{str(r.get('error_cm', '-')):>7} {str(r.get('error_deg', '-')):>8} "
              f"{('-' if not r['accepted'] else 'yes' if r['correct'] else 'NO'):>6} "
              f"{str(r['wall_s_to_accept'] or '-'):>6}")
    print(json.dumps(summary))
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
