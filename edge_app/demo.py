"""The README's main command: the product's main job on a synthetic room.

Renders (or reuses) a room and two camera paths through it, replays the first path without hints
and in incremental mode (saving the room's map as location `demo-room`), then replays the second
path without hints and in revisit mode (hints from the stored map from the first keyframe, fused
back into it; the simulator's two paths share one world frame, so no relocalisation is run), and prints metrics and timings per mode, with the mesh and its accuracy against
the room's reference mesh. The depth comes from the shipped int8 model through onnxruntime.
"""
from __future__ import annotations

import json
from pathlib import Path

from .datasets import OwnSequence
from .progress import frame_bar

LOCATION = "demo-room"


def _scene(out: Path, seed: int, frames: int, variant: int, quiet: bool) -> tuple[OwnSequence, str]:
    from sim.scene import generate_scene
    d = out / (f"scene_seed{seed}" + (f"_path{variant}" if variant else ""))
    if (d / "scene.json").is_file():
        seq = OwnSequence(d)
        if seq.header.get("complete") and len(seq) == frames:
            return seq, "reused"
    st = generate_scene(d, seed=seed, frames=frames, progress=not quiet, overwrite=True, path_variant=variant)
    return OwnSequence(d), f"rendered at {st['fps_rendered']:.1f} frames/s"


def run_demo(out: Path, seed: int = 7, frames: int = 240, quiet: bool = False, model_dir=None,
             precision: str = "int8") -> int:
    from .depth_model import DEFAULT_MODEL_DIR, DepthModel
    from .map_store import MapStore
    from .metrics import mesh_metrics
    from .run import run_session
    from sim.camera import SimulatedCamera

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = DepthModel(model_dir or DEFAULT_MODEL_DIR, precision)
    first, how1 = _scene(out, seed, frames, 0, quiet)
    second, how2 = _scene(out, seed, frames, 1, quiet)
    print(f"room seed {seed}: path 1 {first.path} ({how1}), path 2 {second.path} ({how2}); "
          f"model {model.model_id}")
    store = MapStore(out / "maps")
    if store.exists(LOCATION):
        store.delete(LOCATION)                    # the demo builds the location from scratch
    progress = None if quiet else frame_bar
    runs = [("path 1", "no-hint", first, None), ("path 1", "incremental", first, LOCATION),
            ("path 2", "no-hint", second, None), ("path 2", "revisit", second, LOCATION)]
    rows = []
    for path, mode, seq, loc in runs:
        name = f"{path.replace(' ', '')}_{mode}"
        s = run_session(SimulatedCamera(seq), model, mode, loc, out / name, store, ground_truth=seq,
                        progress=progress, log=(lambda *a: None) if quiet else print, relocalise=False)
        mm = mesh_metrics(out / name / "mesh.ply", seq.path / "mesh.ply", n_points=50_000)
        rows.append({"path": path, "mode": mode, "out": str(out / name), **s, "mesh_metrics": mm})
    head = (f"{'path':7s} {'mode':12s} {'keyframes':>9s} {'Abs Rel':>8s} {'Abs Diff':>9s} {'Sq Rel':>7s} "
            f"{'δ<1.05':>7s} {'δ<1.25':>7s} {'ms/kf':>7s} {'p95':>6s} {'mesh acc m':>10s}")
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        m, kf = r["metrics"], r["per_keyframe_ms"]
        print(f"{r['path']:7s} {r['mode']:12s} {r['predicted']:>9d} {m['abs_rel']:8.4f} {m['abs_diff']:9.4f} "
              f"{m['sq_rel']:7.4f} {m['a5']:7.2f} {m['a25']:7.2f} {kf['median']:7.1f} {kf['p95']:6.1f} "
              f"{r['mesh_metrics']['acc']:10.4f}")
    st = rows[1]["stages_ms"]
    print("incremental, median ms per keyframe by stage: " +
          ", ".join(f"{k} {v['median']:.1f}" for k, v in st.items() if k not in ("decode", "save")))
    print(f"map: location {LOCATION!r} in {out / 'maps'} ({rows[3]['map']['size_bytes'] / 1e6:.2f} MB after the "
          f"revisit); meshes: {rows[1]['mesh']} (incremental), {rows[3]['mesh']} (revisit)")
    (out / "demo.json").write_text(json.dumps(rows, indent=1, default=str))
    print(f"wrote {out / 'demo.json'}")
    return 0
