"""The README's main command, at this stage of the project: render (or reuse) a synthetic room,
replay it through the simulated camera cleanly and with faults, and score what arrived.

The depth model does not exist yet, so the depth scored here is the replayed ground truth
(written as uint16 mm PNGs exactly as predictions will be): it checks the whole replay →
prediction files → `eval depth` path and shows what the camera faults do to a replay.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from .datasets import OwnSequence
from .depth_io import write_depth_png

DEMO_FAULTS = "drop=0.05,corrupt=0.03,nan_pose=0.03,loss=0.01,loss_frames=15,noise_t=0.005,noise_r=0.3"
SCORE_EVERY = 10  # stand-in for keyframe selection: score every 10th delivered frame


def _scene(out: Path, seed: int, frames: int, quiet: bool) -> tuple[OwnSequence, str]:
    from sim.scene import generate_scene
    scene_dir = out / f"scene_seed{seed}"
    if (scene_dir / "sequence.json").is_file():
        seq = OwnSequence(scene_dir)
        if seq.header.get("complete") and len(seq) == frames:
            return seq, "reused"
    stats = generate_scene(scene_dir, seed=seed, frames=frames, progress=not quiet, overwrite=True)
    return OwnSequence(scene_dir), f"rendered at {stats['fps_rendered']:.1f} frames/s"


def _replay(seq: OwnSequence, pred_dir: Path, faults: str, quiet: bool) -> dict:
    from tqdm import tqdm
    from sim.camera import FaultConfig, SimulatedCamera
    pred_dir.mkdir(parents=True, exist_ok=True)
    for old in pred_dir.glob("*.png"):
        old.unlink()
    cam = SimulatedCamera(seq, faults=FaultConfig.parse(faults), seed=1)
    valid = written = 0
    t0 = time.monotonic()
    for n, frame in enumerate(tqdm(cam, total=len(cam), desc="replay", unit="frame", disable=quiet)):
        valid += frame.has_valid_pose
        if n % SCORE_EVERY == 0 and frame.has_valid_pose and frame.depth_hw is not None:
            write_depth_png(pred_dir / f"{frame.frame_id}.png", frame.depth_hw)
            written += 1
    return {"delivered": cam.stats["yielded"], "valid_pose": valid, "scored": written,
            "replay_fps": cam.stats["yielded"] / max(time.monotonic() - t0, 1e-9), "stats": cam.stats}


def run_demo(out: Path, seed: int = 7, frames: int = 240, quiet: bool = False) -> int:
    from .evaluate import evaluate_depth
    out.mkdir(parents=True, exist_ok=True)
    seq, how = _scene(out, seed, frames, quiet)
    print(f"scene: {seq.path} ({len(seq)} frames, {how}); reference mesh {seq.path / 'mesh.ply'}")
    rows = []
    for name, faults in (("clean replay", ""), ("faulty replay", DEMO_FAULTS)):
        rep = _replay(seq, out / name.replace(" ", "_") / "depth", faults, quiet)
        res = evaluate_depth(seq, out / name.replace(" ", "_") / "depth", progress=False)
        rows.append((name, rep, res["mean"]))
    print("\nDepth scored: replayed ground truth (the model comes with a later issue)")
    head = f"{'replay':<14} {'delivered':>9} {'valid pose':>10} {'scored':>6} {'Abs Rel':>8} " \
           f"{'Abs Diff':>8} {'d<1.05':>7} {'frames/s':>9}"
    print(head)
    print("-" * len(head))
    for name, rep, m in rows:
        print(f"{name:<14} {rep['delivered']:>9} {rep['valid_pose']:>10} {rep['scored']:>6} "
              f"{m['abs_rel']:>8.4f} {m['abs_diff']:>8.4f} {m['a5']:>7.2f} {rep['replay_fps']:>9.1f}")
    print(f"\nfaults injected in the faulty replay: {DEMO_FAULTS}")
    print("camera counters:", json.dumps(rows[1][1]["stats"]))
    summary = {name: {**{k: v for k, v in rep.items() if k != "stats"}, "camera": rep["stats"],
                      "metrics": m} for name, rep, m in rows}
    (out / "demo.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {out / 'demo.json'}")
    return 0
