"""Depth and mesh metrics (edge_app.metrics) and prediction-folder scoring (edge_app.evaluate)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_app.depth_io import FrameReadError, write_depth_png
from edge_app.evaluate import (depth_result_to_json, evaluate_depth, find_predictions,
                               format_depth_table, format_mesh_table, load_prediction)
from edge_app.frame import Frame
from edge_app.metrics import INVALID_PRED_DEPTH_M, depth_metrics, mean_metrics, mesh_metrics, resize_nearest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SEVEN = DATA / "7scenes-redkitchen-seq01-dev"


# ------------------------------------------------------------------ depth metrics, by hand

def test_depth_metrics_hand_computed_2x2():
    gt = np.array([[1.0, 2.0], [4.0, 5.0]], dtype=np.float32)
    pred = np.array([[1.07, 2.3], [3.0, 5.0]], dtype=np.float64)
    m = depth_metrics(gt, pred)
    # g - p = -0.07, -0.3, 1.0, 0   ratios 1.07, 1.15, 1.333.., 1
    assert m["valid_pixels"] == 4
    assert m["invalid_pred_pixels"] == 0
    assert m["abs_diff"] == pytest.approx(0.3425, abs=1e-6)         # (0.07+0.3+1+0)/4
    assert m["abs_rel"] == pytest.approx(0.1175, abs=1e-6)          # (0.07+0.15+0.25+0)/4
    assert m["scale_pred_over_gt"] == pytest.approx(1.035, abs=1e-6)  # median of 0.75, 1, 1.07, 1.15
    assert m["sq_rel"] == pytest.approx(0.074975, abs=1e-6)         # (0.0049+0.045+0.25+0)/4
    assert m["rmse"] == pytest.approx(0.5231873469, abs=1e-6)       # sqrt(1.0949/4)
    assert m["log_rmse"] == pytest.approx(0.1634564683, abs=1e-6)
    assert m["a5"] == 25.0
    assert m["a10"] == 50.0
    assert m["a25"] == 75.0


def test_perfect_prediction_is_zero_error():
    gt = np.full((3, 4), 2.5, np.float32)
    m = depth_metrics(gt, gt.copy())
    for k in ("abs_diff", "abs_rel", "sq_rel", "rmse", "log_rmse"):
        assert m[k] == 0.0
    assert m["a5"] == m["a10"] == m["a25"] == 100.0


def test_validity_bounds_are_open_interval():
    gt = np.array([[0.5, 10.0, 0.5001, 9.999],
                   [0.0, np.nan, np.inf, -3.0]], dtype=np.float32)
    pred = np.full(gt.shape, 1.0, np.float32)
    m = depth_metrics(gt, pred)
    assert m["valid_pixels"] == 2          # only 0.5001 and 9.999
    # |g - 1| over the two valid pixels: 0.4999 and 8.999 (float32 GT)
    assert m["abs_diff"] == pytest.approx((0.4999 + 8.999) / 2, abs=1e-5)


def test_no_valid_pixel_returns_none():
    gt = np.array([[0.0, 0.5], [10.0, 12.0]], np.float32)
    assert depth_metrics(gt, np.ones((2, 2), np.float32)) is None
    assert depth_metrics(np.zeros((4, 4), np.float32), np.ones((2, 2), np.float32)) is None


def test_nearest_upsampling_from_half_resolution():
    pred = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    up = resize_nearest(pred, (4, 4))
    np.testing.assert_array_equal(up, np.kron(pred, np.ones((2, 2))))
    gt = np.kron(pred, np.ones((2, 2))).astype(np.float32)
    m = depth_metrics(gt, pred)
    assert m["valid_pixels"] == 16 and m["abs_diff"] == 0.0 and m["a5"] == 100.0
    # one GT pixel off by 1 m inside the bottom-right block: abs_diff = 1/16
    gt[3, 2] = 5.0
    m = depth_metrics(gt, pred)
    assert m["abs_diff"] == pytest.approx(1 / 16)
    assert m["a25"] == pytest.approx(15 / 16 * 100)


def test_aspect_mismatch_rejected():
    with pytest.raises(ValueError, match="aspect"):
        depth_metrics(np.ones((4, 4), np.float32), np.ones((2, 4), np.float32))


def test_one_point_one_times_gt():
    # GT powers of two: 1.1 * g is then exactly float64(1.1) * g, the ratio is exactly
    # float64(1.1), which is NOT < 1.10 (same float): a10 == 0. (With arbitrary float32 GT
    # the ratio rounds to either side of 1.1 pixel by pixel; see the 7-Scenes test.)
    gt = np.array([[1.0, 2.0], [4.0, 8.0]], np.float32)
    m = depth_metrics(gt, 1.1 * gt.astype(np.float64))
    assert m["abs_rel"] == pytest.approx(0.1, abs=1e-12)
    assert m["a5"] == 0.0
    assert m["a10"] == 0.0
    assert m["a25"] == 100.0
    assert m["abs_diff"] == pytest.approx(0.1 * 15 / 4, abs=1e-12)   # 0.1 * (1+2+4+8) / 4


def test_invalid_predictions_count_as_large_errors():
    gt = np.full((2, 2), 2.0, np.float32)
    pred = np.array([[2.0, 0.0], [np.nan, -1.0]], np.float32)
    m = depth_metrics(gt, pred)
    assert INVALID_PRED_DEPTH_M == 1e-3
    assert m["valid_pixels"] == 4               # nothing dropped
    assert m["invalid_pred_pixels"] == 3
    assert m["abs_diff"] == pytest.approx(1.49925, abs=1e-9)     # 3 * 1.999 / 4
    assert m["abs_rel"] == pytest.approx(0.749625, abs=1e-9)     # 3 * 0.9995 / 4
    assert m["log_rmse"] == pytest.approx(6.5825746217, abs=1e-8)  # sqrt(3/4) * ln(2000)
    assert m["a5"] == m["a10"] == m["a25"] == 25.0
    m_inf = depth_metrics(gt, np.array([[2.0, np.inf], [-np.inf, 2.0]], np.float32))
    assert m_inf["invalid_pred_pixels"] == 2
    assert m_inf["abs_diff"] == pytest.approx(0.9995, abs=1e-9)  # 2 * 1.999 / 4
    assert all(math.isfinite(v) for v in m.values())


def test_mean_over_frames_not_pixel_pooled():
    a = depth_metrics(np.array([[2.0]], np.float32), np.array([[2.0]], np.float32))    # 1 pixel, error 0
    b = depth_metrics(np.full((1, 1), 2.0, np.float32), np.full((1, 1), 3.0, np.float32))
    c = depth_metrics(np.full((3, 3), 2.0, np.float32), np.full((3, 3), 3.0, np.float32))  # 9 px, err 1
    mean = mean_metrics([a, c])
    assert mean["frames"] == 2
    assert mean["abs_diff"] == pytest.approx(0.5)          # pixel-pooled would be 0.9
    assert mean["a25"] == pytest.approx(50.0)
    assert mean["valid_pixels"] == pytest.approx(5.0)
    assert mean_metrics([a, b, {"frame_id": 7, **c}])["abs_diff"] == pytest.approx(2 / 3)
    assert mean_metrics([]) == {"frames": 0}


# ------------------------------------------------------------------ mesh metrics

def _box(size=1.0, shift=(0.0, 0.0, 0.0)):
    import open3d as o3d
    m = o3d.geometry.TriangleMesh.create_box(size, size, size)
    m.translate(np.asarray(shift, dtype=np.float64))
    return m


def test_mesh_identical_is_near_zero():
    m = mesh_metrics(_box(0.2), _box(0.2), n_points=50_000)
    assert set(m) == {"acc", "comp", "chamfer", "prec", "recall", "fscore"}
    assert m["chamfer"] < 0.002
    assert m["fscore"] > 0.999
    # deterministic with a seed
    assert mesh_metrics(_box(0.2), _box(0.2), n_points=5_000, seed=3) == \
        mesh_metrics(_box(0.2), _box(0.2), n_points=5_000, seed=3)


def test_mesh_shift_3cm_and_10cm():
    ref = _box(1.0)
    m3 = mesh_metrics(_box(1.0, (0.03, 0, 0)), ref, n_points=30_000)
    # the two faces normal to x are 3 cm away, the other four mostly coincide
    assert 0.005 < m3["acc"] < 0.035 and 0.005 < m3["comp"] < 0.035
    assert m3["prec"] > 0.95 and m3["recall"] > 0.95
    m10 = mesh_metrics(_box(1.0, (0.10, 0, 0)), ref, n_points=30_000)
    assert m10["acc"] > m3["acc"] and m10["comp"] > m3["comp"]
    assert m10["prec"] < 0.8 and m10["recall"] < 0.8 and m10["fscore"] < 0.8
    assert m10["acc"] < 0.1


def test_mesh_distance_cap(tmp_path):
    import open3d as o3d
    far = _box(1.0, (5.0, 0, 0))
    o3d.io.write_triangle_mesh(str(tmp_path / "far.ply"), far)
    o3d.io.write_triangle_mesh(str(tmp_path / "ref.obj"), _box(1.0))
    m = mesh_metrics(tmp_path / "far.ply", str(tmp_path / "ref.obj"), n_points=5_000)
    assert m["acc"] == 1.0 and m["comp"] == 1.0 and m["chamfer"] == 1.0
    assert m["prec"] == 0.0 and m["recall"] == 0.0 and m["fscore"] == 0.0
    # a point cloud is used as is
    pts = np.array([[0.5, 0.5, 1.0], [0.0, 0.2, 0.3], [1.0, 1.0, 0.0]])
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    same = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.copy()))
    mp = mesh_metrics(pcd, same, n_points=5_000)
    assert mp["chamfer"] == 0.0 and mp["fscore"] == 1.0
    mb = mesh_metrics(pcd, _box(1.0), n_points=5_000)      # points on the box's surface
    assert mb["acc"] < 0.03 and mb["prec"] == 1.0


def test_mesh_errors_name_the_file(tmp_path):
    import open3d as o3d
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a mesh at all")
    with pytest.raises(ValueError, match="bad.ply"):
        mesh_metrics(bad, _box())
    with pytest.raises(ValueError, match="missing.ply"):
        mesh_metrics(_box(), tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="empty"):
        mesh_metrics(o3d.geometry.TriangleMesh(), _box())


def test_format_tables():
    t = format_depth_table({"abs_diff": 0.12345, "abs_rel": 0.05, "sq_rel": 0.01, "rmse": 0.2,
                            "log_rmse": 0.1, "a5": 64.756, "a10": 80.0, "a25": 97.0, "frames": 15},
                           title="7-Scenes")
    assert t.splitlines()[0] == "7-Scenes"
    assert "Abs Diff" in t and "δ<1.25" in t and "0.1235" in t and "64.76" in t and "15" in t
    head, _, vals = t.splitlines()[1:]
    assert len(head) == len(vals)
    mt = format_mesh_table({"acc": 0.05, "comp": 0.06, "chamfer": 0.055, "prec": 0.7,
                            "recall": 0.6, "fscore": 0.646})
    assert "Chamfer" in mt and "0.0550" in mt and "0.6460" in mt


# ------------------------------------------------------------------ prediction folders

def test_find_predictions_naming(tmp_path):
    d = tmp_path / "pred"
    with pytest.raises(FileNotFoundError, match="pred"):
        find_predictions(d)
    d.mkdir()
    assert find_predictions(d) == {}
    np.save(d / "38.npy", np.ones((2, 2), np.float32))
    np.save(d / "000052.npy", np.ones((2, 2), np.float32))
    write_depth_png(d / "7.png", np.ones((2, 2), np.float32))
    (d / "intrinsics.json").write_text("{}")
    (d / "frame-12.npy").write_bytes(b"")
    (d / "99.npy.tmp").write_bytes(b"")
    found = find_predictions(d)
    assert list(found) == [7, 38, 52]
    assert found[52].name == "000052.npy"
    np.save(d / "038.npy", np.ones((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"038\.npy.*38\.npy|38\.npy.*038\.npy"):
        find_predictions(d)
    (d / "038.npy").unlink()
    write_depth_png(d / "38.png", np.ones((2, 2), np.float32))
    with pytest.raises(ValueError, match=r"38\.npy.*38\.png|38\.png.*38\.npy"):
        find_predictions(d)


def test_load_prediction_npy_and_png(tmp_path):
    a = np.array([[1.5, np.nan], [0.0, 2.25]], np.float64)
    np.save(tmp_path / "1.npy", a)
    p = load_prediction(tmp_path / "1.npy")
    assert p.dtype == np.float32 and p.shape == (2, 2)
    assert p[0, 0] == 1.5 and np.isnan(p[0, 1])
    write_depth_png(tmp_path / "2.png", np.array([[1.2344, 1.2346], [0.0, 3.0]], np.float32))
    q = load_prediction(tmp_path / "2.png")
    assert q.dtype == np.float32
    np.testing.assert_allclose(q, [[1.234, 1.235], [0.0, 3.0]], atol=1e-6)
    np.save(tmp_path / "3.npy", np.ones((1, 2, 2), np.float32))
    with pytest.raises(FrameReadError, match="3.npy"):
        load_prediction(tmp_path / "3.npy")
    np.save(tmp_path / "4.npy", np.ones((2, 2), np.uint16))
    with pytest.raises(FrameReadError, match="4.npy.*float"):
        load_prediction(tmp_path / "4.npy")
    (tmp_path / "5.npy").write_bytes(b"garbage")
    with pytest.raises(FrameReadError, match="5.npy"):
        load_prediction(tmp_path / "5.npy")
    ok, enc = cv2.imencode(".png", np.full((2, 2), 100, np.uint8))
    (tmp_path / "6.png").write_bytes(enc.tobytes())
    with pytest.raises(FrameReadError, match="6.png"):
        load_prediction(tmp_path / "6.png")


def _own_sequence(path: Path) -> None:
    from edge_app.datasets.own import SequenceWriter
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    rgb = np.zeros((6, 8, 3), np.uint8)
    with SequenceWriter(path) as w:
        w.add(Frame(rgb, K, np.eye(4), 0.0, 0, depth_hw=np.full((6, 8), 2.0, np.float32)))
        w.add(Frame(rgb, K, np.eye(4), 0.1, 5, depth_hw=np.full((6, 8), 4.0, np.float32)))
        w.add(Frame(rgb, K, np.eye(4), 0.2, 10, depth_hw=np.zeros((6, 8), np.float32)))  # no valid GT
        w.add(Frame(rgb, K, np.eye(4), 0.3, 15, depth_hw=None))                          # no GT at all


def test_evaluate_depth_own_sequence(tmp_path):
    from edge_app.datasets import open_sequence
    _own_sequence(tmp_path / "seq")
    seq = open_sequence(tmp_path / "seq")
    pred = tmp_path / "pred"
    pred.mkdir()
    with pytest.raises(ValueError, match="no predictions"):
        evaluate_depth(seq, pred, progress=False)
    np.save(pred / "0.npy", np.full((3, 4), 2.2, np.float32))    # half resolution, +10 %
    write_depth_png(pred / "000005.png", np.full((6, 8), 4.0, np.float32))  # exact
    np.save(pred / "10.npy", np.ones((6, 8), np.float32))
    np.save(pred / "15.npy", np.ones((6, 8), np.float32))
    (pred / "intrinsics.json").write_text("{}")
    res = evaluate_depth(seq, pred, progress=False)
    assert [f["frame_id"] for f in res["per_frame"]] == [0, 5]
    assert [s["frame_id"] for s in res["skipped"]] == [10, 15]
    assert res["mean"]["frames"] == 2
    assert res["per_frame"][0]["abs_rel"] == pytest.approx(0.1, abs=1e-6)
    assert res["per_frame"][0]["valid_pixels"] == 48
    assert res["per_frame"][1]["abs_diff"] == 0.0
    assert res["mean"]["abs_rel"] == pytest.approx(0.05, abs=1e-6)
    assert res["mean"]["a25"] == 100.0
    js = depth_result_to_json(res)
    assert list(js)[:9] == ["abs_diff", "abs_rel", "sq_rel", "rmse", "log_rmse", "a5", "a10", "a25",
                            "frames"]
    assert js["frames"] == 2 and len(js["per_frame"]) == 2
    assert [s["frame_id"] for s in js["skipped_frames"]] == [10, 15]
    json.loads(json.dumps(js))            # serialisable
    # the path form works too
    assert evaluate_depth(tmp_path / "seq", pred, progress=False)["mean"] == res["mean"]
    # ids that are not frames of the sequence are an error naming them
    np.save(pred / "3.npy", np.ones((6, 8), np.float32))
    np.save(pred / "999.npy", np.ones((6, 8), np.float32))
    with pytest.raises(ValueError, match="3, 999"):
        evaluate_depth(seq, pred, progress=False)
    (pred / "3.npy").unlink()
    (pred / "999.npy").unlink()
    # a prediction with another aspect ratio names the file
    np.save(pred / "0.npy", np.ones((4, 4), np.float32))
    with pytest.raises(ValueError, match="0.npy"):
        evaluate_depth(seq, pred, progress=False)
    # nothing scorable at all
    for f in ("0.npy", "000005.png"):
        (pred / f).unlink()
    with pytest.raises(ValueError, match="none of the 2"):
        evaluate_depth(seq, pred, progress=False)


@pytest.mark.skipif(not SEVEN.is_dir(), reason=f"7-Scenes dev data not found at {SEVEN} "
                    "(lives in ../shared/data, not in the repository)")
def test_evaluate_depth_7scenes_1p1(tmp_path):
    from edge_app.datasets import open_sequence
    seq = open_sequence(SEVEN)
    ids = seq.frame_ids()[::20][:10]
    for fid in ids:
        gt = seq.read(seq.index_of(fid)).depth_hw
        np.save(tmp_path / f"{fid}.npy", (gt * np.float32(1.1)).astype(np.float32))
    res = evaluate_depth(seq, tmp_path, progress=False)
    mean = res["mean"]
    assert mean["frames"] == len(ids) == 10
    assert res["skipped"] == []
    assert mean["abs_rel"] == pytest.approx(0.1, abs=1e-6)
    assert mean["a5"] == 0.0
    assert mean["a25"] == 100.0
    # the 1.10 threshold: float32 rounding of 1.1 * g puts the ratio on either side of 1.1,
    # so a10 is neither 0 nor 100 in general; it is only bounded here.
    assert 0.0 <= mean["a10"] <= 100.0
    assert all(f["invalid_pred_pixels"] == 0 for f in res["per_frame"])
