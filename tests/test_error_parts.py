"""Where a prediction's error lies (`edge_app.error_parts`, `edge-app eval depth --parts --picture`):
known errors put in by hand come out in the part they were put in."""
import json

import cv2
import numpy as np
import pytest

from edge_app.error_parts import error_picture, frame_error_parts, pool_parts
from edge_app.frame import Frame


def _step_scene(h=96, w=128):
    """A wall at 2 m with a box at 1 m in the middle: one closed depth edge."""
    gt = np.full((h, w), 2.0)
    gt[30:66, 40:88] = 1.0
    return gt


def _part(pooled, name):
    return next(p for p in pooled["parts"] if p["part"] == name)


def test_a_uniform_scale_error_is_all_scale_and_all_low_frequency():
    gt = _step_scene()
    pooled = pool_parts([frame_error_parts(gt, gt * 1.2)])
    assert pooled["abs_rel"] == pytest.approx(0.2) and pooled["mean_scale"] == pytest.approx(1.2)
    assert pooled["scaled_abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert pooled["low_frequency_share"] == pytest.approx(1.0)
    for name in ("near depth edges", "away from edges", "depth 1-2 m", "depth 2-3 m"):
        assert _part(pooled, name)["abs_rel"] == pytest.approx(0.2), name
    assert _part(pooled, "depth 1-2 m")["pixel_share"] == pytest.approx(36 * 48 / (96 * 128))
    assert not any(p["part"].endswith("image") for p in pooled["parts"])       # no image given


def test_an_error_at_the_depth_edges_is_found_there_and_is_not_low_frequency():
    gt = _step_scene()
    pred = cv2.blur(gt, (5, 5), borderType=cv2.BORDER_REPLICATE)             # blurred across the edge only
    pooled = pool_parts([frame_error_parts(gt, pred)])
    near, away = _part(pooled, "near depth edges"), _part(pooled, "away from edges")
    assert pooled["abs_rel"] > 0.01
    assert away["abs_rel"] == pytest.approx(0.0, abs=1e-12) and near["error_share"] == pytest.approx(1.0)
    assert 0 < near["pixel_share"] < 0.3
    assert pooled["low_frequency_share"] < 0.5        # too near on one side, too far on the other


def test_pixel_noise_is_high_frequency_and_an_error_on_flat_image_regions_is_found_there():
    rng = np.random.default_rng(0)
    gt = _step_scene()
    noisy = pool_parts([frame_error_parts(gt, gt * np.exp(rng.normal(0, 0.1, gt.shape)))])
    assert noisy["low_frequency_share"] < 0.2
    assert noisy["scaled_abs_rel"] == pytest.approx(noisy["abs_rel"], rel=0.05)
    rgb = np.full(gt.shape + (3,), 128, np.uint8)
    rgb[:, :64] = rng.integers(0, 255, (gt.shape[0], 64, 3))                    # textured left, flat right
    pred = gt.copy()
    pred[:, 80:] *= 1.1                                                          # wrong on the flat side only
    pooled = pool_parts([frame_error_parts(gt, pred, rgb)])
    assert _part(pooled, "textured image")["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert _part(pooled, "flat image")["abs_rel"] > 0.05
    assert _part(pooled, "flat image")["error_share"] == pytest.approx(1.0)


def test_a_frame_scores_as_depth_metrics_scores_it_holes_in_the_prediction_included():
    from edge_app.metrics import depth_metrics
    gt = _step_scene()
    pred = gt * 1.1
    pred[:10, :10] = np.nan                      # counted as 1 mm, as the metrics count it
    pred[50, 50] = 0.0
    a = frame_error_parts(gt, pred[::2, ::2])    # half size: resized nearest like the metrics
    assert a["abs_rel_sum"] / a["pixels"] == pytest.approx(depth_metrics(gt, pred[::2, ::2])["abs_rel"])
    with pytest.raises(ValueError, match="aspect ratio"):
        frame_error_parts(gt, gt[:, :40])


def test_frames_pool_by_pixels_and_a_frame_without_ground_truth_is_left_out():
    gt = _step_scene()
    a, b = frame_error_parts(gt, gt * 1.1), frame_error_parts(gt[:48], gt[:48] * 1.4)
    assert frame_error_parts(np.zeros_like(gt), gt) is None
    pooled = pool_parts([a, None, b])
    assert pooled["frames"] == 2
    assert pooled["abs_rel"] == pytest.approx((0.1 * gt.size + 0.4 * gt[:48].size) / (gt.size + gt[:48].size))
    with pytest.raises(ValueError, match="no frame with valid ground truth"):
        pool_parts([None])


def test_error_picture_has_one_row_per_frame_and_colours_the_ratio():
    gt = _step_scene(48, 64)
    pred = gt.copy()
    pred[:, :32] *= 1.5                                                         # too far on the left
    pred[:, 32:] /= 1.5                                                         # too near on the right
    gt[0, 0] = 0                                                                # no ground truth there
    rgb = np.zeros((48, 64, 3), np.uint8)
    img = error_picture([(7, rgb, gt, pred), (9, rgb, gt, gt)], width_px=1280)
    assert img.shape == (2 * 48 * 5, 1280, 3) and img.dtype == np.uint8
    ratio = img[:240, 960:]                                                      # the first row's ratio panel
    left, right = ratio[120, 40], ratio[120, 280]
    assert left[2] == 255 and left[0] == 0 and right[0] == 255 and right[2] == 0      # red far, blue near
    with pytest.raises(ValueError, match="no frames"):
        error_picture([])


def test_eval_depth_cli_prints_the_parts_writes_them_and_draws_the_picture(tmp_path, capsys):
    from edge_app.cli import main
    from edge_app.datasets.own import SequenceWriter
    gt = _step_scene(48, 64).astype(np.float32)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    rgb = np.zeros((48, 64, 3), np.uint8)
    with SequenceWriter(tmp_path / "seq") as w:
        for i in range(3):
            w.add(Frame(rgb, K, np.eye(4), 0.1 * i, i, depth_hw=gt))
    pred = tmp_path / "pred"
    pred.mkdir()
    for i, s in enumerate((1.0, 1.1, 1.3)):
        np.save(pred / f"{i}.npy", gt * np.float32(s))
    png, js = tmp_path / "err.png", tmp_path / "m.json"
    assert main(["eval", "depth", "-q", "--dataset", str(tmp_path / "seq"), "--pred", str(pred), "--parts",
                 "--picture", str(png), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "where the error lies" in out and "near depth edges" in out and "frames 0, 1, 2" in out
    m = json.loads(js.read_text())
    assert m["parts"]["frames"] == 3 and m["parts"]["mean_scale"] == pytest.approx((1.0 + 1.1 + 1.3) / 3)
    assert cv2.imread(str(png)).shape == (3 * 240, 1280, 3)
    assert main(["eval", "depth", "-q", "--dataset", str(tmp_path / "seq"), "--pred", str(pred),
                 "--picture", str(png), "--picture-frames", "2,5"]) == 2
    assert "--picture-frames: [5] not among the scored frames (0, 1, 2)" in capsys.readouterr().err
    assert main(["eval", "depth", "-q", "--dataset", str(tmp_path / "seq"), "--pred", str(pred),
                 "--picture-frames", "2"]) == 2
    assert "give --picture too" in capsys.readouterr().err
