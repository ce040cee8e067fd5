"""Render the synthetic training and validation rooms (issue 4).

`python -m models.scenes --root DIR --train 160 --val 8` renders one procedural room per seed
with `sim.scene.generate_scene` at the model's input size. Each seed also draws its camera speed,
so the set covers slow and fast motion; room size, layout, textures, lighting and clutter vary
with the seed inside the generator. Already rendered seeds are kept (the command resumes).

Seeds: training 1000.., validation 9000.. (never trained on).

`--look-around P` gives each leg of the training paths probability P of turning to a new view from
almost the same spot (`sim.scene.generate_scene(look_around=)`); the validation rooms keep the
plain paths so that validation figures stay comparable between runs. `--inset-bake` (generator
1.2) renders every room, validation included, without the dark creases of the 1.0/1.1 light
baking along edges where two surfaces meet (`sim.scene.bake_points`). A root holds one setting:
rendering into a root made with another is refused.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim.rooms import render_scenes, scene_dir, scene_settings  # noqa: F401  (the training set's rooms)

TRAIN_SEED0 = 1000
VAL_SEED0 = 9000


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
    ap.add_argument("--textures", default=None,
                    help="texture folder (default: ../shared/data/textures/permissive, else procedural)")
    ap.add_argument("--raycaster", default="open3d", choices=("open3d", "torch", "torch-cuda"),
                    help="ray caster of the renderer: Open3D's, or sim.torch_raycast's (a GPU machine without "
                         "Open3D: torch-cuda)")
    ap.add_argument("--look-around", type=float, default=0.0,
                    help="probability that a training path's leg turns from almost the same spot (0-1)")
    ap.add_argument("--inset-bake", action="store_true",
                    help="light baking off the edges where surfaces meet (generator 1.2; no dark creases)")
    a = ap.parse_args(argv)
    if not 0 <= a.look_around <= 1:
        ap.error(f"--look-around must be in [0, 1], got {a.look_around}")
    w, h = (int(v) for v in a.size.lower().split("x"))
    train = range(TRAIN_SEED0, TRAIN_SEED0 + a.train)
    val = range(VAL_SEED0, VAL_SEED0 + a.val)
    try:
        render_scenes(a.root, train, a.frames, (w, h), a.fps, a.workers, look_around=a.look_around,
                      raycaster=a.raycaster, textures_dir=a.textures, inset_bake=a.inset_bake)
        render_scenes(a.root, val, a.val_frames, (w, h), a.fps, a.workers, raycaster=a.raycaster,
                      textures_dir=a.textures, inset_bake=a.inset_bake)
    except ValueError as e:
        ap.error(str(e))
    (Path(a.root) / "splits.json").write_text(json.dumps({"train": list(train), "val": list(val),
                                                          "size_wh": [w, h], "fps": a.fps,
                                                          "look_around": a.look_around,
                                                          "inset_bake": a.inset_bake}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
