"""The data-consistency check (`edge_app.consistency`, `edge-app eval consistency`): at which depth
scale do a dataset's images agree with its ground truth and poses?"""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import render_room
from edge_app.consistency import check_consistency, pairs_image, pairwise_scales


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A rendered room: images, depth and poses agree by construction."""
    return render_room(tmp_path_factory, 31337, frames=30)


class _ScaledPoses:
    """The room with every camera position times `s`: the images now agree with depth x s."""

    def __init__(self, seq, s: float):
        self.seq, self.s = seq, s

    def __len__(self):
        return len(self.seq)

    def read(self, i):
        f = self.seq.read(i)
        T = np.array(f.world_T_cam, np.float64)
        T[:3, 3] *= self.s
        return dataclasses.replace(f, world_T_cam=T)


def test_a_rendered_room_agrees_with_itself(room):
    res = check_consistency(room)
    assert len(res["keyframes"]) >= 5 and res["flagged"] == [] and res["geometry_abs_rel"] < 0.03
    for r in res["keyframes"]:
        assert abs(np.log(r["best_scale"])) < np.log(1.05), r
        assert all(s["ncc_at_1"] > 0.8 for s in r["sources"]), r


def test_poses_at_the_wrong_scale_are_found_and_flagged(room):
    res = check_consistency(_ScaledPoses(room, 1.3))
    scales = [r["best_scale"] for r in res["keyframes"]]
    assert abs(np.log(np.median(scales) / 1.3)) < np.log(1.05), scales
    assert len(res["flagged"]) >= 0.8 * len(res["keyframes"])
    with pytest.raises(ValueError, match="scales"):
        check_consistency(room, scales=(1.1, 1.2, 1.3))


def test_cli_prints_the_table_and_writes_json(room, tmp_path):
    import cv2
    out, png = tmp_path / "c.json", tmp_path / "pairs.png"
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "eval", "consistency", "--dataset", str(room.path),
                        "--frames", "16", "--json", str(out), "--pairs", str(png), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "keyframes flagged" in r.stdout and "best depth scale per keyframe pair" in r.stdout
    res = json.loads(out.read_text())
    assert res["keyframes"] and {"best_scale", "flagged", "sources"} <= set(res["keyframes"][0])
    n = len(res["pairs"]["frame_ids"])
    assert n >= 3 and cv2.imread(str(png)).shape[:2] == pairs_image(res["pairs"]).shape[:2]


class _SegmentScaled(_ScaledPoses):
    """Camera positions from frame id `start` on scaled by `s` about the position of that frame:
    relative poses within that segment are s times too long, those before it are right."""

    def __init__(self, seq, s: float, start):
        super().__init__(seq, s)
        self.start = start
        first = next(f for f in map(seq.read, range(len(seq))) if f.frame_id == start)
        self.origin = np.array(first.world_T_cam, np.float64)[:3, 3]

    def read(self, i):
        f = self.seq.read(i)
        if f.frame_id < self.start:
            return f
        T = np.array(f.world_T_cam, np.float64)
        T[:3, 3] = self.origin + self.s * (T[:3, 3] - self.origin)
        return dataclasses.replace(f, world_T_cam=T)


def test_pairwise_scales_find_the_segment_whose_relative_poses_are_wrong(room):
    """Pairs within the correct part agree (scale 1); pairs within the part whose relative
    poses are 1.3x too long agree on 1.3; the picture shows agreement in green."""
    res = pairwise_scales(room)
    ids = res["frame_ids"]
    vals = [v for row in res["best_scale"] for v in row if v is not None]
    assert len(ids) >= 6 and len(vals) >= len(ids) and all(abs(np.log(v)) < np.log(1.05) for v in vals)
    assert all(res["best_scale"][i][i] is None for i in range(len(ids)))
    img = pairs_image(res, cell_px=20)
    a, b = next((a, b) for a in range(len(ids)) for b in range(len(ids)) if res["best_scale"][a][b] is not None)
    centre = lambda a, b: img[48 + a * 20 + 3, 48 + b * 20 + 3]   # noqa: E731  (a corner away from the text)
    assert centre(a, b)[1] > 150 and centre(a, b)[2] < 100          # green
    assert tuple(centre(0, 0)) == (200, 200, 200)                     # the diagonal: not compared
    start = ids[len(ids) // 2]
    seg = pairwise_scales(_SegmentScaled(room, 1.3, start))
    late = [i for i, f in enumerate(seg["frame_ids"]) if f >= start]
    early = [i for i, f in enumerate(seg["frame_ids"]) if f < start]
    within = lambda part: [seg["best_scale"][a][b] for a in part for b in part  # noqa: E731
                           if seg["best_scale"][a][b] is not None]
    assert len(within(early)) >= 2 and len(within(late)) >= 2
    assert all(abs(np.log(v)) < np.log(1.05) for v in within(early)), within(early)
    assert np.median(within(late)) == pytest.approx(1.3, rel=0.05), within(late)
    with pytest.raises(ValueError, match="two keyframes"):
        pairwise_scales(room, frames=1)


def test_7scenes_dev_keyframes_whose_images_disagree_with_their_poses(seven_scenes_path):
    """Measured 2026-12-17: on 4 of the 15 dev keyframes the sources agree on a depth 1.18-1.38x
    the ground truth; the step-3978 model predicts 1.11-1.44x too far on those same frames."""
    from edge_app.datasets import open_sequence
    res = check_consistency(open_sequence(seven_scenes_path))
    assert len(res["keyframes"]) == 15
    assert res["flagged"] == [131, 142, 183, 193]
    by_id = {r["frame_id"]: r["best_scale"] for r in res["keyframes"]}
    assert all(by_id[k] > 1.15 for k in res["flagged"])
    assert res["geometry_abs_rel"] == pytest.approx(np.mean([abs(s - 1) for s in by_id.values()]))


def test_eval_model_scores_the_agreeing_and_the_flagged_keyframes_apart(room, tmp_path):
    """`eval model --consistency`: on a room that agrees with itself every checked keyframe is in
    the agreeing part, none is flagged, and the agreeing part's metrics are the mode's own."""
    out = tmp_path / "m.json"
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "eval", "model", "--dataset", str(room.path),
                        "--modes", "no-hint", "--frames", "16", "--consistency", "--json", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "agreeing Abs Rel" in r.stdout and "flagged kf" in r.stdout
    res = json.loads(out.read_text())
    part = res["consistency"]["split"][0]
    assert res["consistency"]["flagged"] == [] and part["flagged"]["frames"] == 0
    mode = res["results"][0]
    assert part["agreeing"]["frames"] == mode["mean"]["frames"] >= 3
    assert part["agreeing"]["abs_rel"] == pytest.approx(mode["mean"]["abs_rel"])
