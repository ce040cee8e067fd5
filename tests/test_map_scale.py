"""Scaling a hinted prediction to the map (`edge_app.map_scale`): the factor itself, and the
pipeline with a real TSDF and the shipped model, where the predictions follow the map's scale."""
import numpy as np
import pytest

from edge_app.map_scale import MapScaleConfig, map_scale_factor, scale_to_map
from edge_app.metrics import sample_at_size
from edge_app.pipeline import DepthPipeline
from edge_app.tsdf_map import TsdfMap


def test_the_factor_is_the_median_ratio_over_the_hinted_pixels():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (96, 128)).astype(np.float32)
    hint = depth * 1.3
    hint[:, :40] = 0                                   # no hint there
    hint[:20, 40:] *= 3.0                              # a wrong part, under half of the hinted pixels
    f = map_scale_factor(depth, hint)
    assert f == pytest.approx(1.3, rel=1e-5)
    scaled, g = scale_to_map(depth, hint)
    assert g == f and scaled.dtype == np.float32
    np.testing.assert_allclose(scaled, depth * 1.3, rtol=1e-5)


def test_invalid_pixels_do_not_count_and_stay_invalid():
    depth = np.full((96, 128), 2.0, np.float32)
    hint = np.full_like(depth, 2.2)
    depth[:10] = np.nan
    depth[10:20] = 0
    hint[20:30] = np.inf
    f = map_scale_factor(depth, hint)
    assert f == pytest.approx(1.1, rel=1e-5)
    scaled, _ = scale_to_map(depth, hint)
    assert np.isnan(scaled[:10]).all() and (scaled[10:20] == 0).all()


def test_too_little_hint_leaves_the_prediction_alone():
    depth = np.full((96, 128), 2.0, np.float32)
    hint = np.zeros_like(depth)
    hint[:9] = 3.0                                     # 9.4 % of the pixels
    assert map_scale_factor(depth, hint) is None
    out, f = scale_to_map(depth, hint)
    assert f is None and out is depth
    assert scale_to_map(depth, None) == (depth, None)
    hint[:10] = 3.0                                    # 10.4 %
    assert map_scale_factor(depth, hint) == pytest.approx(1.5)


def test_the_factor_is_clipped_and_bad_input_is_refused():
    depth = np.full((96, 128), 1.0, np.float32)
    assert map_scale_factor(depth, depth * 5) == pytest.approx(1.6)
    assert map_scale_factor(depth, depth / 5) == pytest.approx(1 / 1.6)
    assert map_scale_factor(depth, depth * 5, MapScaleConfig(max_factor=6.0)) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="same size"):
        map_scale_factor(depth, np.ones((48, 64), np.float32))
    with pytest.raises(ValueError, match="min_coverage"):
        MapScaleConfig(min_coverage=0.0)
    with pytest.raises(ValueError, match="max_factor"):
        MapScaleConfig(max_factor=0.9)


def _ground_truth_map(frames, scale: float) -> TsdfMap:
    m = TsdfMap()
    for f in frames:
        m.integrate(f.depth_hw * np.float32(scale), f.K_33, f.world_T_cam)
    return m


def _pred_over_gt(kfs, frames_by_id, hint_map: TsdfMap = None) -> np.ndarray:
    """Per keyframe, median prediction / ground truth at the output size; with `hint_map`, only
    over the pixels where that map renders a hint."""
    r = []
    for k in kfs:
        h, w = k.depth_hw.shape
        gt = sample_at_size(frames_by_id[k.frame_id].depth_hw, (w, h))
        ok = (gt > 0) & (k.depth_hw > 0)
        if hint_map is not None:
            ok &= hint_map.render(k.K_33, k.world_T_cam, (w, h))[0] > 0
        r.append(np.median(k.depth_hw[ok] / gt[ok]))
    return np.array(r)


@pytest.mark.parametrize("map_scale_factor_", [1.0, 1.2])
def test_predictions_follow_the_scale_of_the_map_they_are_hinted_from(room, model, map_scale_factor_):
    """A revisit of a map fused from the ground truth times s: with `map_scale`, every hinted
    keyframe comes out at s times the ground truth where the map gives a hint (within 2 %),
    whatever the model's own scale is, and nearer s over the whole image; without it, the depth
    keeps the model's own scale. The stored map takes the scaled predictions, so it keeps s;
    without the option, at s = 1.2, the model's own scale wears it away. (The map covers about
    half of each image: it holds the room to the fusion's 3.5 m; elsewhere the model's own error,
    which is not one factor, stays.)"""
    frames = [room.read(i) for i in range(len(room))]
    by_id = {f.frame_id: f for f in frames}
    runs = {}
    for on in (False, True):
        pipe = DepthPipeline(model, "revisit", tsdf=_ground_truth_map(frames, map_scale_factor_),
                             map_scale=MapScaleConfig() if on else None)
        kfs = [k for k in (pipe.process(f) for f in frames) if k is not None]
        runs[on] = (kfs, pipe.stats.summary(), pipe.tsdf)
    hint_map = _ground_truth_map(frames, map_scale_factor_)         # as the revisit found it
    plain, scaled = (_pred_over_gt(runs[on][0], by_id, hint_map) for on in (False, True))
    assert len(scaled) >= 5
    assert all(k.map_scale is not None for k in runs[True][0]) and all(k.map_scale is None for k in runs[False][0])
    np.testing.assert_allclose(scaled, map_scale_factor_, rtol=0.02)
    assert np.abs(np.log(plain / map_scale_factor_)).max() > 0.05          # the model alone is off by more
    whole_plain, whole_scaled = (np.abs(np.log(_pred_over_gt(runs[on][0], by_id) / map_scale_factor_))
                                 for on in (False, True))
    assert whole_scaled.mean() < 0.5 * whole_plain.mean()
    assert runs[True][1]["map_scale"]["scaled"] == len(scaled) and "map_scale" not in runs[False][1]
    assert runs[True][1]["stages_ms"]["map_scale"]["n"] == len(scaled)
    for a, b in zip(*(runs[on][0] for on in (False, True))):
        np.testing.assert_allclose(b.model_depth_hw * b.map_scale, b.depth_hw, rtol=1e-5)
        assert a.model_depth_hw is a.depth_hw
    k = runs[True][0][-1]
    gt = sample_at_size(by_id[k.frame_id].depth_hw, k.depth_hw.shape[::-1])
    ends = []
    for on in (False, True):
        r = runs[on][2].render(k.K_33, k.world_T_cam, k.depth_hw.shape[::-1])[0]
        ok = (r > 0) & (gt > 0)
        ends.append(abs(np.log(np.median(r[ok] / gt[ok]) / map_scale_factor_)))
    assert ends[1] < 0.01
    if map_scale_factor_ > 1.0:                # 1.2 the model's predictions disagree with: they wear it away
        assert ends[0] > 0.1


def test_the_sessions_own_map_takes_the_predictions_unscaled(room, model):
    """Incremental mode (the session's own map, here started from the ground truth x 1.2): the
    keyframes are scaled, but the map takes the model's own predictions, so the map, the hints
    and the model's predictions are the same as without the option (no feedback that could lock
    the map to its first keyframes' scale)."""
    frames = [room.read(i) for i in range(len(room))]
    runs = {}
    for on in (False, True):
        pipe = DepthPipeline(model, "incremental", tsdf=_ground_truth_map(frames, 1.2),
                             map_scale=MapScaleConfig() if on else None)
        runs[on] = ([k for k in (pipe.process(f) for f in frames) if k is not None], pipe.tsdf)
    (plain, plain_map), (scaled, scaled_map) = runs[False], runs[True]
    factors = [k.map_scale for k in scaled if k.map_scale is not None]   # the rest: too little hint
    assert len(scaled) == len(plain) and len(factors) >= 5 and np.median(factors) > 1.1
    for a, b in zip(plain, scaled):
        np.testing.assert_allclose(b.model_depth_hw, a.depth_hw, rtol=1e-5)
    k = plain[-1]
    ends = [m.render(k.K_33, k.world_T_cam, k.depth_hw.shape[::-1])[0] for m in (plain_map, scaled_map)]
    np.testing.assert_allclose(ends[1], ends[0], rtol=1e-5, atol=1e-6)


def test_no_hint_mode_is_never_scaled(room, model):
    frames = [room.read(i) for i in range(20)]
    pipe = DepthPipeline(model, "no-hint", map_scale=MapScaleConfig())
    kfs = [k for k in (pipe.process(f) for f in frames) if k is not None]
    assert kfs and all(k.map_scale is None for k in kfs) and "map_scale" not in pipe.stats.summary()


def test_eval_model_map_scale_reports_the_factors(room, tmp_path, capsys):
    """`eval model --map-scale`: a hinted mode says how many keyframes it scaled and by what, the
    no-hint one scales none (offline here: this room is mostly beyond the fusion's 3.5 m, so the
    incremental map gives hints to 2 % of the pixels, too few to scale by); `--record` (the
    default pipeline's figures) refuses it."""
    import json
    from edge_app.cli import main
    out = tmp_path / "e.json"
    assert main(["eval", "model", "-q", "--dataset", str(room.path), "--modes", "no-hint,offline",
                 "--frames", "24", "--map-scale", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    got = json.loads(out.read_text())
    assert got["map_scale"] is True and "hinted predictions scaled to the map" in printed
    no_hint, off = got["results"]
    assert "map_scale" not in no_hint and "map_scale" not in no_hint["stages_ms"]
    s = off["map_scale"]
    assert 1 <= s["scaled"] <= off["keyframes"] and 1 / 1.6 <= s["min"] <= s["median"] <= s["max"] <= 1.6
    assert f"offline: {s['scaled']} scaled, median x{s['median']:.3f}" in printed
    assert main(["eval", "model", "-q", "--dataset", str(room.path), "--modes", "no-hint", "--map-scale",
                 "--record", "x"]) != 0
    assert "--map-scale out" in capsys.readouterr().err



def test_run_map_scale_writes_the_scaled_depth(room, tmp_path):
    """`run --map-scale` (offline: pass 2 hints from pass 1's map, which the option leaves alone,
    so the model predicts the same): each written depth map is the one without the option times
    one factor, within the factors timings.json reports, and the median of them is its median."""
    import json
    from edge_app.cli import main
    from edge_app.depth_io import read_depth_png
    outs = {}
    for flag in ([], ["--map-scale"]):
        o = tmp_path / ("scaled" if flag else "plain")
        assert main(["run", "-q", "--source", f"replay:{room.path}", "--mode", "offline", "--location", "r",
                     "--maps", str(tmp_path / "maps"), "--out", str(o), "--frames", "24", *flag]) == 0
        outs[bool(flag)] = o
    s = json.loads((outs[True] / "timings.json").read_text())["map_scale"]
    assert "map_scale" not in json.loads((outs[False] / "timings.json").read_text())
    names = sorted(p.name for p in (outs[False] / "depth").glob("*.png"))
    assert names == sorted(p.name for p in (outs[True] / "depth").glob("*.png")) and s["scaled"] == len(names)
    ratios = []
    for n in names:
        a, b = (read_depth_png(outs[on] / "depth" / n) for on in (False, True))
        ok = (a > 0.5) & (b > 0)
        r = b[ok] / a[ok]
        assert np.percentile(r, 99) - np.percentile(r, 1) < 0.005, n          # one factor per image (mm steps)
        ratios.append(np.median(r))
    assert s["min"] - 0.002 <= min(ratios) and max(ratios) <= s["max"] + 0.002
    assert np.median(ratios) == pytest.approx(s["median"], abs=0.002)


def test_the_offline_map_holds_the_scaled_depth(room, model):
    """Offline pass 2 hints from pass 1's map, so its own map (the run's, the one stored) takes
    the scaled depth it outputs: the same map as fusing the returned keyframes afresh."""
    from edge_app.pipeline import run_offline
    frames = [room.read(i) for i in range(24)]
    kfs, _, p2 = run_offline(frames, model, map_scale=MapScaleConfig())
    assert kfs and all(k.map_scale is not None for k in kfs)
    again = TsdfMap()
    for k in kfs:
        again.integrate(k.depth_hw, k.K_33, k.world_T_cam)
    k = kfs[-1]
    a, b = (m.render(k.K_33, k.world_T_cam, k.depth_hw.shape[::-1])[0] for m in (p2.tsdf, again))
    assert np.count_nonzero(a) > 0.3 * a.size
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
