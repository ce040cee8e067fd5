"""Scores over several unseen synthetic rooms, rendered by seed (issue 4).

The 7-Scenes dev frames are 15 keyframes of one kitchen, and on 4 of them the poses disagree with
the images (`edge-app eval consistency`). The generator's rooms have exact poses and depth, so
they show what the model does where matching is reliable; one room is not enough to judge by
(on seed 27182 the step-3978 model looked fine with hints, on four others it did not). Each seed
is rendered like a validation room (`sim.rooms.render_scenes`: the seed's own camera speed, 10
fps) at the model's input size. It is then scored by the single-dataset code (`evaluate_modes`,
`probe_hints`), so a room's row equals `eval model / eval hints --dataset` on its folder. Seeds
the model was trained on are refused (its manifest lists them).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional, Sequence

import numpy as np

if TYPE_CHECKING:
    from .depth_model import DepthModel
# The scoring code (the pipeline, hence Open3D: seconds to import) and the dataset readers (cv2)
# are imported where they run: the CLI reads this module's defaults to build its parser, for
# every command.

DEFAULT_ROOMS = (27182, 31415, 16180, 24601, 77777)
ROOM_FRAMES = 40
ROOM_FPS = 10.0


def parse_seeds(text: str) -> list[int]:
    """'27182,31415' -> [27182, 31415]; ValueError naming the problem for anything else."""
    try:
        seeds = [int(s) for s in str(text).split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"room seeds must be comma-separated integers, got {text!r}") from None
    if not seeds:
        raise ValueError("no room seeds given")
    if any(s < 0 for s in seeds):
        raise ValueError(f"room seeds must be >= 0, got {seeds}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"room seeds repeat: {seeds}")
    return seeds


def parse_view_median(text) -> Optional[tuple[float, float]]:
    """'0.8,2.0' -> (0.8, 2.0) metres (0 < lo < hi); None -> None; ValueError naming the problem."""
    if text is None:
        return None
    try:
        lo, hi = (float(v) for v in str(text).split(","))
    except ValueError:
        raise ValueError(f"a view range must be LO,HI in metres, got {text!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"a view range must have 0 < LO < HI (metres), got {text!r}")
    return lo, hi


def check_unseen(model: DepthModel, seeds: Sequence[int]) -> None:
    """Refuse seeds the model's manifest lists as training rooms (scores on them would not say
    how it does on rooms it has not seen)."""
    trained = set(model.manifest.get("training", {}).get("train_seeds", []))
    seen = sorted(set(seeds) & trained)
    if seen:
        raise ValueError(f"rooms {seen} are training rooms of {model.model_id} (see its manifest): "
                         "choose seeds it was not trained on")


def room_datasets(model: DepthModel, seeds: Sequence[int], root, frames: int = ROOM_FRAMES,
                  log: Callable = print, view_median_m=None, kitchen: bool = False) -> list[Path]:
    """Render (or reuse, when already complete under `root`) one room per seed at the model's
    input size; returns their dataset folders in seed order. A reused room rendered with another
    frame count, size, frame rate or view range is refused (`render_scenes`: ValueError naming
    it), not scored silently. view_median_m: (lo, hi) metres, the camera paths' view range
    (`sim.scene.generate_scene`; e.g. (0.8, 2.0) for close-range rooms); None = the default.
    kitchen: the rooms also get kitchen runs along one or two walls (`generate_scene`)."""
    from sim.rooms import render_scenes
    check_unseen(model, seeds)
    if frames < 2:
        raise ValueError(f"a room needs at least 2 frames, got {frames}")
    return render_scenes(root, seeds, frames, model.image_wh, ROOM_FPS, log=log, view_median_m=view_median_m,
                         kitchen=kitchen)


def evaluate_rooms(model: DepthModel, seeds: Sequence[int], root, modes: Sequence[str],
                   room_frames: int = ROOM_FRAMES, progress=None, log: Callable = print,
                   hint_band_px: int = 0, refine_poses: Optional[str] = None,
                   map_scale: bool = False, hint_min_confidence: Optional[float] = None,
                   view_median_m=None, kitchen: bool = False) -> dict:
    """{"rooms": [{"seed", "path", "results" (as `evaluate_modes`)}], "modes", "summary": {mode:
    {"abs_rel" (mean over rooms), "change_pct" (mean over rooms of the change against no hint,
    when no-hint was run), "better" (rooms where it beat no hint)}}}."""
    from .datasets import open_sequence
    from .model_eval import evaluate_modes
    rooms = []
    for seed, path in zip(seeds, room_datasets(model, seeds, root, room_frames, log, view_median_m, kitchen)):
        rooms.append({"seed": seed, "path": str(path),
                      "results": evaluate_modes(open_sequence(path), model, modes, progress=progress,
                                                hint_band_px=hint_band_px, refine_poses=refine_poses, map_scale=map_scale,
                                                hint_min_confidence=hint_min_confidence)})
    summary = {}
    for i, mode in enumerate(modes):
        rel = np.array([r["results"][i]["mean"]["abs_rel"] for r in rooms])
        s = {"abs_rel": float(rel.mean())}
        if "no-hint" in modes and mode != "no-hint":
            j = list(modes).index("no-hint")
            base = np.array([r["results"][j]["mean"]["abs_rel"] for r in rooms])
            s["change_pct"] = float(np.mean(100 * (rel / base - 1)))
            s["better"] = int(np.sum(rel < base))
        summary[mode] = s
    return {"model": model.model_id, "modes": list(modes), "room_frames": room_frames, "rooms": rooms,
            "hint_band_px": hint_band_px, "refine_poses": refine_poses, "map_scale": map_scale,
            "hint_min_confidence": hint_min_confidence, "summary": summary}


def format_rooms_modes_table(res: dict) -> str:
    """One row per room: no-hint Abs Rel and each hint mode's change against it (or each mode's
    Abs Rel without a no-hint run), then the mean over rooms and how many rooms each mode helped."""
    modes = res["modes"]
    rel = "no-hint" in modes
    others = [m for m in modes if m != "no-hint"] if rel else modes
    head = f"{'room':>8s} {'kf':>3s}" + (f" {'no-hint':>8s}" if rel else "") + "".join(f" {m:>12s}" for m in others)
    lines = [f"{res['model']} on {len(res['rooms'])} unseen rooms ({res['room_frames']} frames each)"
             + ("; hint modes as Abs Rel change against no hint" if rel else "; Abs Rel"), head, "-" * len(head)]
    for r in res["rooms"]:
        by = {x["mode"]: x["mean"]["abs_rel"] for x in r["results"]}
        kf = r["results"][0]["mean"]["frames"]
        cells = [f"{100 * (by[m] / by['no-hint'] - 1):+11.1f}%" if rel else f"{by[m]:12.4f}" for m in others]
        lines.append(f"{r['seed']:>8d} {kf:>3d}" + (f" {by['no-hint']:8.4f}" if rel else "") + " ".join([""] + cells))
    s = res["summary"]
    lines.append("-" * len(head))
    cells = [f"{s[m]['change_pct']:+11.1f}%" if rel else f"{s[m]['abs_rel']:12.4f}" for m in others]
    lines.append(f"{'mean':>8s} {'':>3s}" + (f" {s['no-hint']['abs_rel']:8.4f}" if rel else "") + " ".join([""] + cells))
    if rel:
        n = len(res["rooms"])
        lines.append(f"{'helped':>8s} {'':>3s} {'':>8s}" + "".join(f" {str(s[m]['better']) + '/' + str(n):>12s}"
                                                             for m in others))
    return "\n".join(lines)


def probe_rooms(model: DepthModel, seeds: Sequence[int], root, wrong_scale: float = 1.25,
                confidences: Sequence[float] = (0.05, 0.5), room_frames: int = ROOM_FRAMES,
                progress: Optional[Callable] = None, log: Callable = print,
                pose_scale: Optional[float] = None, view_median_m=None, kitchen: bool = False) -> dict:
    """`probe_hints` on each room: {"rooms": [{"seed", "path", **probe, "effect": hint_effect}],
    "passed": {"correct_lowers": {conf: rooms}, "wrong_less_at_low": rooms}, ...}; with
    `pose_scale`, also the off-scale cases, and "passed"["hint_mends_poses"]: {conf: rooms where
    the correct hint lowers the error of off-scale poses}."""
    from .datasets import open_sequence
    from .hint_probe import hint_effect, probe_hints
    rooms = []
    for seed, path in zip(seeds, room_datasets(model, seeds, root, room_frames, log, view_median_m, kitchen)):
        p = probe_hints(open_sequence(path), model, wrong_scale, confidences, progress=progress, pose_scale=pose_scale)
        rooms.append({"seed": seed, "path": str(path), **p, "effect": hint_effect(p)})
    passed = {"correct_lowers": {c: sum(r["effect"]["correct_lowers"][c] for r in rooms) for c in confidences},
              "wrong_less_at_low": sum(r["effect"]["wrong_less_at_low"] for r in rooms)}
    if pose_scale:
        passed["hint_mends_poses"] = {c: sum(r["effect"]["hint_mends_poses"][c] for r in rooms) for c in confidences}
    return {"model": model.model_id, "room_frames": room_frames, "wrong_scale": wrong_scale,
            "confidences": list(confidences), "rooms": rooms, "passed": passed,
            **({"pose_scale": pose_scale} if pose_scale else {})}


def format_rooms_probe_table(res: dict) -> str:
    """One row per room: no-hint Abs Rel, the change with a correct and a wrong hint at each
    confidence; then the mean change and how many rooms show what issue 4 asks of the Hint MLP."""
    confs = res["confidences"]
    off = "pose_scale" in res
    own = all(f"own @ {c:g}" in r["cases"] for r in res["rooms"] for c in confs)
    cols = ([f"correct {c:g}" for c in confs] + [f"wrong {c:g}" for c in confs]
            + ([f"own {c:g}" for c in confs] if own else [])
            + (["poses off"] + [f"off+hint {c:g}" for c in confs] if off else []))
    head = f"{'room':>8s} {'kf':>3s} {'no hint':>8s}" + "".join(f" {c:>11s}" for c in cols)
    lines = [f"hint response of {res['model']} on {len(res['rooms'])} unseen rooms ({res['room_frames']} frames "
             f"each; Abs Rel change against no hint; wrong = mean of ground truth x and ÷ {res['wrong_scale']:g})",
             head, "-" * len(head)]
    changes = []
    for r in res["rooms"]:
        base = r["cases"]["no hint"]["abs_rel"]
        ch = [100 * (r["cases"][f"correct @ {c:g}"]["abs_rel"] / base - 1) for c in confs]
        ch += [100 * (r["wrong"][c] / base - 1) for c in confs]
        if own:
            ch += [100 * (r["cases"][f"own @ {c:g}"]["abs_rel"] / base - 1) for c in confs]
        if off:
            ch += [100 * (v / base - 1) for v in (r["off_scale"]["none"], *(r["off_scale"]["correct"][c] for c in confs))]
        changes.append(ch)
        lines.append(f"{r['seed']:>8d} {r['keyframes']:>3d} {base:8.4f}" + "".join(f" {x:+10.1f}%" for x in ch))
    lines.append("-" * len(head))
    lines.append(f"{'mean':>8s} {'':>3s} {np.mean([r['cases']['no hint']['abs_rel'] for r in res['rooms']]):8.4f}"
                 + "".join(f" {x:+10.1f}%" for x in np.mean(changes, axis=0)))
    n, p = len(res["rooms"]), res["passed"]
    lines.append("issue 4's hint effect, rooms that show it: a correct hint lowers the error "
                 + ", ".join(f"{p['correct_lowers'][c]}/{n} at {c:g}" for c in confs)
                 + f"; a wrong hint hurts less at {min(confs):g} than at {max(confs):g}: {p['wrong_less_at_low']}/{n}")
    if own:
        lines.append("own = the room's own no-hint depth as the hint (it says nothing new); it moves that depth x "
                     + ", ".join(f"{np.mean([r['own_shift'][c] for r in res['rooms']]):.3f} at {c:g}" for c in confs)
                     + " (mean over rooms of the median ratio)")
    if off:
        lines.append(f"poses off = source baselines x and ÷ {res['pose_scale']:g} (mean), no hint; off+hint: the same "
                     "with the correct hint; rooms where that hint lowers their error: "
                     + ", ".join(f"{p['hint_mends_poses'][c]}/{n} at {c:g}" for c in confs))
    return "\n".join(lines)
