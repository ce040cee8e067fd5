"""The README's main command, at this stage of the project: render (or reuse) a synthetic room,
replay it through the simulated camera cleanly and with faults, score what arrived, then fuse
the room into a location map, render hints from it and score its mesh.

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


def _map_stage(seq: OwnSequence, out: Path) -> dict:
    """Fuse every 5th frame's ground truth into a TSDF, save it as the demo location, render a
    hint at every 10th pose, export the mesh and score it against the scene's reference mesh."""
    from .fuse import depth_for_fusion
    from .map_store import MapStore
    from .metrics import mesh_metrics
    from .tsdf_map import TsdfMap
    m = TsdfMap()
    fused = []
    t_int, t_ren, rels = [], [], []
    for i in range(0, len(seq), 5):
        f = seq.read(i)
        d, K = depth_for_fusion(f, None, None, (256, 192))
        t0 = time.perf_counter()
        m.integrate(d, K, f.world_T_cam)
        t_int.append(time.perf_counter() - t0)
        fused.append((d, K, f.world_T_cam))
    for d, K, T in fused[::2]:  # every 10th frame, rendered from the finished map
        t0 = time.perf_counter()
        hint, _ = m.render(K, T, (256, 192), min_confidence=0.025)
        t_ren.append(time.perf_counter() - t0)
        both = (hint > 0) & (d > 0)
        rels.append(float((abs(hint[both] - d[both]) / d[both]).mean()))
    store = MapStore(out / "maps")
    saved = store.save("demo-room", m, {"model_id": "ground-truth", "frames": len(t_int)})
    mesh_path = out / "map_mesh.ply"
    store.export("demo-room", mesh_path)
    mm = mesh_metrics(mesh_path, seq.path / "mesh.ply", n_points=100_000)
    return {"fused_frames": len(t_int), "blocks": m.num_blocks, "map_bytes": saved["size_bytes"],
            "integrate_ms": 1000 * float(sorted(t_int)[len(t_int) // 2]),
            "render_ms": 1000 * float(sorted(t_ren)[len(t_ren) // 2]),
            "hint_abs_rel": float(sum(rels) / len(rels)), "mesh": mm, "mesh_path": str(mesh_path)}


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
    ms = _map_stage(seq, out)
    mm = ms["mesh"]
    print(f"\nMap (ground truth of every 5th frame fused at 256x192, location 'demo-room' in {out / 'maps'}):")
    print(f"{'fused':>6} {'blocks':>7} {'file MB':>8} {'integrate ms':>13} {'hint ms':>8} {'hint Abs Rel':>13} "
          f"{'acc m':>7} {'comp m':>7} {'F@5cm':>6}")
    print(f"{ms['fused_frames']:>6} {ms['blocks']:>7} {ms['map_bytes'] / 1e6:>8.2f} {ms['integrate_ms']:>13.1f} "
          f"{ms['render_ms']:>8.1f} {ms['hint_abs_rel']:>13.4f} {mm['acc']:>7.4f} {mm['comp']:>7.4f} "
          f"{mm['fscore']:>6.3f}")
    print(f"mesh: {ms['mesh_path']} (scored against {seq.path / 'mesh.ply'}; completion counts the parts "
          "of the room the camera never saw)")
    summary = {name: {**{k: v for k, v in rep.items() if k != "stats"}, "camera": rep["stats"],
                      "metrics": m} for name, rep, m in rows}
    summary["map"] = ms
    (out / "demo.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {out / 'demo.json'}")
    return 0
