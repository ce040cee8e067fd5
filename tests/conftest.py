"""Shared fixtures: the real data folder (skips where absent) and a small analytic sequence."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("DEPTHAI_TELEMETRY", "0")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("EDGE_APP_SHARED_DATA", REPO.parent / "shared" / "data"))
SEVEN_SCENES = SHARED_DATA / "7scenes-redkitchen-seq01-dev"
ICL_NUIM = SHARED_DATA / "icl-nuim-livingroom1"


@pytest.fixture(scope="session")
def seven_scenes_path() -> Path:
    if not (SEVEN_SCENES / "frame-000000.color.jpg").is_file():
        pytest.skip(f"real 7-Scenes dev data not present at {SEVEN_SCENES} (../shared/data is not "
                    "part of a user's clone)")
    return SEVEN_SCENES


def plane_frames(n: int = 8, size_wh=(64, 48), step_m: float = 0.05):
    """Frames of a camera sliding sideways and turning slightly in front of the tilted plane
    z = 2 + 0.3 x (world, metres). Depth is exact (ray-plane intersection), RGB a checkerboard
    painted on the plane, so every pixel's colour and depth follow from the pose."""
    from edge_app.frame import Frame
    from edge_app.geometry import rotation_about
    w, h = size_wh
    f = 0.8 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays_c = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u, float)], -1)
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = rotation_about([0, 1, 0], np.radians(2.0 * i))
        T[:3, 3] = [step_m * i, 0.02 * i, 0.0]
        d_w = rays_c @ T[:3, :3].T
        o = T[:3, 3]
        # plane: z - 0.3 x - 2 = 0
        s = (2 + 0.3 * o[0] - o[2]) / (d_w[..., 2] - 0.3 * d_w[..., 0])
        depth = s.astype(np.float32)  # rays have z = 1 in the camera, so s is z-depth
        p = o + s[..., None] * d_w
        check = ((np.floor(p[..., 0] / 0.4) + np.floor(p[..., 1] / 0.4)) % 2).astype(np.uint8)
        rgb = np.stack([check * 200 + 30, 255 - check * 150, (np.arange(w)[None] * 3 % 255).repeat(h, 0)], -1)
        frames.append(Frame(rgb_hw3=rgb.astype(np.uint8), K_33=K, world_T_cam=T, timestamp_s=i / 30.0,
                            frame_id=i, depth_hw=depth))
    return frames


def render_room(tmp_path_factory, seed: int, frames: int = 40, textures_dir=None):
    """A room from the scene generator at the edge model's input size, as an own-format sequence;
    pick a seed outside the training (1000-1159) and validation (9000-9007) seeds. `textures_dir`:
    None = the generator's default (../shared/data's textures where present, else procedural)."""
    from edge_app.datasets import OwnSequence
    from sim.scene import generate_scene
    d = tmp_path_factory.mktemp("room") / "seq"
    generate_scene(d, seed=seed, frames=frames, size_wh=(256, 192), fps=10, progress=False,
                   textures_dir=textures_dir)
    return OwnSequence(d)


@pytest.fixture(scope="session")
def room(tmp_path_factory):
    """40 frames of a room the model never trained on (seed 31337, outside the training and
    validation seeds), exact poses; a module's own `room` fixture takes its place there."""
    return render_room(tmp_path_factory, 31337)


@pytest.fixture(scope="session")
def model():
    """The shipped edge model, int8."""
    from edge_app.depth_model import DepthModel
    return DepthModel(precision="int8")


@pytest.fixture
def plane_sequence(tmp_path):
    """An own-format sequence of `plane_frames` (PNG colour, so pixels round-trip exactly)."""
    from edge_app.datasets import OwnSequence, write_sequence
    frames = plane_frames()
    write_sequence(frames, tmp_path / "plane", rgb_ext=".png")
    return OwnSequence(tmp_path / "plane"), frames
