"""Procedural rooms rendered by seed, as the training and validation sets and the unseen-room
evaluations use them (issue 4).

One room per seed with `sim.scene.generate_scene`; each seed also draws its camera speed, so a set
covers slow and fast motion (room size, layout, textures, lighting and clutter vary with the seed
inside the generator). Rendering resumes: complete rooms are kept.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np


def scene_dir(root, seed: int) -> Path:
    return Path(root) / f"scene_{seed:05d}"


def scene_settings(seed: int) -> dict:
    """Per-seed render settings: camera speed 0.6-1.8x the generator's handheld speed."""
    rng = np.random.default_rng([seed, 77])
    return {"speed": float(np.round(rng.uniform(0.6, 1.8), 3))}


def reused_mismatch(folder: Path, frames: int, size_wh, fps: float, look_around: float,
                    inset_bake: bool = False, view_median_m=None, kitchen: bool = False) -> dict:
    """{setting: (rendered, asked)} for each setting in which the complete scene in `folder`
    differs from the set being rendered (frame count, image size, frame rate, look_around,
    inset_bake, view_median_m, kitchen): a set mixes no rooms of another kind."""
    from edge_app.datasets import OwnSequence
    meta = json.loads((folder / "scene.json").read_text())
    have = {"frames": len(OwnSequence(folder)) if (folder / "frames.jsonl").is_file() else None,
            "size_wh": list(meta["size_wh"]) if meta.get("size_wh") is not None else None,
            "fps": meta.get("fps"), "look_around": float(meta.get("look_around", 0.0)),
            "inset_bake": bool(meta.get("inset_bake", False)), "view_median_m": meta.get("view_median_m"),
            "kitchen": bool(meta.get("kitchen", False))}
    want = {"frames": int(frames), "size_wh": list(size_wh), "fps": float(fps), "look_around": float(look_around),
            "inset_bake": bool(inset_bake),
            "view_median_m": [float(v) for v in view_median_m] if view_median_m is not None else None,
            "kitchen": bool(kitchen)}
    return {k: (have[k], want[k]) for k in want if have[k] != want[k]}


def _render_one(job) -> dict:
    from sim.scene import generate_scene

    out, seed, frames, size_wh, fps, look_around, raycaster, textures_dir, inset_bake, view_median_m, kitchen = job
    if out.exists():
        shutil.rmtree(out)                        # an interrupted render: start it again
    return generate_scene(out, seed=seed, frames=frames, size_wh=size_wh, fps=fps, progress=False,
                          look_around=look_around, raycaster=raycaster, textures_dir=textures_dir,
                          inset_bake=inset_bake, view_median_m=view_median_m, kitchen=kitchen,
                          **scene_settings(seed))


def render_scenes(root, seeds, frames: int, size_wh=(256, 192), fps: float = 10.0, workers: int = 1,
                  log=print, look_around: float = 0.0, raycaster: str = "open3d",
                  textures_dir=None, inset_bake: bool = False, view_median_m=None,
                  kitchen: bool = False) -> list[Path]:
    """Render every seed not yet complete under `root` (in `workers` processes); returns the
    scene folders in seed order. A scene is complete once its `scene.json` exists (the
    generator writes it last). A complete scene rendered with another frame count, size, frame
    rate, `look_around`, `inset_bake`, `view_median_m` or `kitchen` raises ValueError (naming it and
    the settings) before anything is rendered, rather than mixing rooms of two kinds in one set.
    `raycaster`, `textures_dir`, `inset_bake`, `view_median_m` and `kitchen`: as
    `sim.scene.generate_scene`."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    seeds = list(seeds)
    for s in seeds:
        folder = scene_dir(root, s)
        if (folder / "scene.json").is_file():
            diff = reused_mismatch(folder, frames, size_wh, fps, look_around, inset_bake, view_median_m, kitchen)
            if diff:
                raise ValueError(f"{folder} was rendered with " + ", ".join(f"{k}={h}" for k, (h, _) in diff.items())
                                 + ", asked for " + ", ".join(f"{k}={w}" for k, (_, w) in diff.items())
                                 + "; use another folder")
    todo = [(scene_dir(root, s), s, frames, tuple(size_wh), fps, look_around, raycaster, textures_dir,
             bool(inset_bake), view_median_m, bool(kitchen))
            for s in seeds if not (scene_dir(root, s) / "scene.json").is_file()]
    t0 = time.perf_counter()
    if workers > 1:
        from multiprocessing import get_context
        pool = get_context("spawn").Pool(workers)
        results = pool.imap_unordered(_render_one, todo)
    else:
        pool, results = None, map(_render_one, todo)
    try:
        for i, st in enumerate(results):
            rate = (i + 1) / (time.perf_counter() - t0)
            log(f"scene {st['seed']}: {st['frames']} frames in {st['seconds']:.1f} s, room {st['room_size_m']} m, "
                f"[{i + 1}/{len(todo)}, {rate * 60:.1f} scenes/min, ETA {(len(todo) - i - 1) / rate / 60:.1f} min]")
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return [scene_dir(root, s) for s in seeds]
