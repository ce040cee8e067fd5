"""Render the synthetic training and validation rooms (issue 4).

`python -m models.scenes --root DIR --train 160 --val 8` renders one procedural room per seed
with `sim.scene.generate_scene` at the model's input size. Each seed also draws its camera speed,
so the set covers slow and fast motion; room size, layout, textures, lighting and clutter vary
with the seed inside the generator. Already rendered seeds are kept (the command resumes).

Seeds: training 1000.., validation 9000.. (never trained on).

`--look-around P` gives each leg of the training paths probability P of turning to a new view from
almost the same spot (`sim.scene.generate_scene(look_around=)`); the validation rooms keep the
plain paths so that validation figures stay comparable between runs. A root holds one setting:
rendering into a root made with another is refused.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

TRAIN_SEED0 = 1000
VAL_SEED0 = 9000


def scene_dir(root, seed: int) -> Path:
    return Path(root) / f"scene_{seed:05d}"


def scene_settings(seed: int) -> dict:
    """Per-seed render settings: camera speed 0.6-1.8x the generator's handheld speed."""
    rng = np.random.default_rng([seed, 77])
    return {"speed": float(np.round(rng.uniform(0.6, 1.8), 3))}


def _render_one(job) -> dict:
    from sim.scene import generate_scene

    out, seed, frames, size_wh, fps, look_around = job
    if out.exists():
        shutil.rmtree(out)                        # an interrupted render: start it again
    return generate_scene(out, seed=seed, frames=frames, size_wh=size_wh, fps=fps, progress=False,
                          look_around=look_around, **scene_settings(seed))


def render_scenes(root, seeds, frames: int, size_wh=(256, 192), fps: float = 10.0, workers: int = 1,
                  log=print, look_around: float = 0.0) -> list[Path]:
    """Render every seed not yet complete under `root` (in `workers` processes); returns the
    scene folders in seed order. A scene is complete once its `scene.json` exists (the
    generator writes it last). A complete scene rendered with another `look_around` raises
    ValueError (naming it) rather than mixing two kinds of path in one set."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    seeds = list(seeds)
    for s in seeds:
        info = scene_dir(root, s) / "scene.json"
        if info.is_file():
            have = float(json.loads(info.read_text()).get("look_around", 0.0))
            if have != look_around:
                raise ValueError(f"{info.parent}: rendered with look_around={have:g}, asked for "
                                 f"{look_around:g}; use another --root")
    todo = [(scene_dir(root, s), s, frames, tuple(size_wh), fps, look_around) for s in seeds
            if not (scene_dir(root, s) / "scene.json").is_file()]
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, help="output folder (one sub-folder per seed)")
    ap.add_argument("--train", type=int, default=160, help="number of training seeds")
    ap.add_argument("--val", type=int, default=8, help="number of validation seeds")
    ap.add_argument("--frames", type=int, default=120, help="frames per training scene")
    ap.add_argument("--val-frames", type=int, default=60, help="frames per validation scene")
    ap.add_argument("--size", default="256x192", help="image size WxH (the model's input size)")
    ap.add_argument("--fps", type=float, default=10.0, help="frame rate of the camera path")
    ap.add_argument("--workers", type=int, default=1, help="rendering processes")
    ap.add_argument("--look-around", type=float, default=0.0,
                    help="probability that a training path's leg turns from almost the same spot (0-1)")
    a = ap.parse_args(argv)
    if not 0 <= a.look_around <= 1:
        ap.error(f"--look-around must be in [0, 1], got {a.look_around}")
    w, h = (int(v) for v in a.size.lower().split("x"))
    train = range(TRAIN_SEED0, TRAIN_SEED0 + a.train)
    val = range(VAL_SEED0, VAL_SEED0 + a.val)
    try:
        render_scenes(a.root, train, a.frames, (w, h), a.fps, a.workers, look_around=a.look_around)
        render_scenes(a.root, val, a.val_frames, (w, h), a.fps, a.workers)
    except ValueError as e:
        ap.error(str(e))
    (Path(a.root) / "splits.json").write_text(json.dumps({"train": list(train), "val": list(val),
                                                          "size_wh": [w, h], "fps": a.fps,
                                                          "look_around": a.look_around}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
