"""edge_app.source_poses: each source's pose checked against the images (epipolar, no depth) and
refined where they disagree (PnP against the source's depth, or epipolar); in the pipeline, only
the relative poses the depth model sees change."""
import json

import cv2
import numpy as np
import pytest

from edge_app.frame import scale_K
from edge_app.geometry import rotation_angle_deg
from edge_app.metrics import depth_metrics, sample_at_size
from edge_app.pipeline import DepthPipeline
from edge_app.source_poses import SourcePoseConfig, SourcePoseRefiner

OUT_WH = (128, 96)


def _rotated(world_T_cam: np.ndarray, deg: float, axis=(0.0, 1.0, 0.0)) -> np.ndarray:
    """The camera turned by `deg` about an axis of its own frame (a pose error of VIO's kind)."""
    R = cv2.Rodrigues(np.radians(deg) * np.asarray(axis, np.float64))[0]
    T = np.array(world_T_cam, np.float64)
    T[:3, :3] = T[:3, :3] @ R
    return T


def _depth_at_output(f):
    """Ground-truth depth at the model's output size, with K for it."""
    h, w = f.rgb_hw3.shape[:2]
    return sample_at_size(f.depth_hw, OUT_WH), scale_K(f.K_33, (w, h), OUT_WH)


def _rel_error(a_T_b: np.ndarray, want_T: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(want_T) @ a_T_b
    return rotation_angle_deg(d[:3, :3]), float(np.linalg.norm(d[:3, 3]))


def test_exact_poses_are_kept_and_a_turned_source_is_refined_back(room):
    r = SourcePoseRefiner()
    cur_f, src_f = room.read(20), room.read(14)
    cur = r.features(cur_f.rgb_hw3, cur_f.K_33, cur_f.world_T_cam)
    src = r.features(src_f.rgb_hw3, src_f.K_33, src_f.world_T_cam)
    depth, K = _depth_at_output(src_f)
    pose, check = r.refine(cur, src, depth, K)
    assert check.status == "agrees" and check.matches >= 30, check
    assert check.given_px < 1.0 and pose is src.world_T_cam           # untouched
    # the quick pass (no fit) and the full test, each alone, agree with the exact pose
    quick = SourcePoseRefiner(SourcePoseConfig(quick_px=2.0)).refine(cur, src, depth, K)
    full = SourcePoseRefiner(SourcePoseConfig(quick_px=0.0)).refine(cur, src, depth, K)
    assert quick[1].status == full[1].status == "agrees" and quick[0] is full[0] is src.world_T_cam
    assert np.isnan(quick[1].fitted_px) and full[1].fitted_px < 1.0
    # the source's pose turned by 1.5 degrees: the images disagree with it, and PnP on the
    # source's depth (at the model's output size, as the pipeline has it) brings it back to
    # within half of that (0.35 degrees here: 256x192 images, 128x96 depth)
    true_src_T_cur = np.linalg.inv(src_f.world_T_cam) @ cur_f.world_T_cam
    wrong = r.features(src_f.rgb_hw3, src_f.K_33, _rotated(src_f.world_T_cam, 1.5))
    pose, check = r.refine(cur, wrong, depth, K)
    assert check.status == "refined", check
    assert check.given_px > 2 * check.fitted_px and check.pnp_inliers >= 30
    assert check.refined_px < check.given_px
    rot_err, trans_err = _rel_error(np.linalg.inv(pose) @ cur_f.world_T_cam, true_src_T_cur)
    assert rot_err < 0.75 and trans_err < 0.05, (rot_err, trans_err)
    # without the source's depth it is flagged but kept
    pose, check = r.refine(cur, wrong, None, None)
    assert check.status == "no depth" and pose is wrong.world_T_cam
    # an image without texture has nothing to check against
    blank = r.features(np.full_like(src_f.rgb_hw3, 128), src_f.K_33, src_f.world_T_cam)
    pose, check = r.refine(cur, blank, depth, K)
    assert check.status == "few matches" and pose is blank.world_T_cam
    with pytest.raises(ValueError, match="method"):
        SourcePoseRefiner(SourcePoseConfig(method="icp"))
    # the CLI's choices (written there, not imported: cv2) are these methods
    from edge_app.cli import REFINE_POSES_METHODS
    from edge_app.source_poses import METHODS
    assert REFINE_POSES_METHODS == METHODS


def test_a_baseline_of_the_wrong_length_is_rescaled_against_the_usual_one(room):
    """A source whose pose agrees with the images in direction but not in length (VIO's scale
    off for a moment) is rescaled by its own depth, measured against the length that fitted the
    recent agreeing sources: here the depth is the ground truth 0.85x (a model that far too near),
    so a length check against 1 would have rescaled every exact pose too."""
    r = SourcePoseRefiner()
    key = room.read(20)
    cur = r.features(key.rgb_hw3, key.K_33, key.world_T_cam)

    def check(i: int, length: float = 1.0):
        f = room.read(i)
        T = np.array(f.world_T_cam, np.float64)
        T[:3, 3] = key.world_T_cam[:3, 3] + length * (T[:3, 3] - key.world_T_cam[:3, 3])
        depth, K = _depth_at_output(f)
        pose, c = r.refine(cur, r.features(f.rgb_hw3, f.K_33, T), depth * 0.85, K)
        true_T = np.linalg.inv(f.world_T_cam) @ key.world_T_cam
        got_T = np.linalg.inv(pose) @ key.world_T_cam
        return c, np.linalg.norm(got_T[:3, 3]) / np.linalg.norm(true_T[:3, 3]), _rel_error(got_T, true_T)[0]

    c, _, _ = check(14, 1.6)
    assert c.status == "agrees" and c.length_scale < 0.7, c        # no usual length yet: kept
    for i in range(8, 20):                                          # exact poses: each fits at about 0.85
        c, length, _ = check(i)
        assert c.status == "agrees" and 0.8 < c.length_scale < 0.9, (i, c)
    for wrong in (1.6, 0.75):
        c, length, rot_deg = check(14, wrong)
        assert c.status == "rescaled" and abs(length - 1) < 0.05 and rot_deg < 1e-6, (wrong, c, length)
    c, length, _ = check(14, 1.15)                                  # within a model's own scale error: kept
    assert c.status == "agrees" and length == pytest.approx(1.15)
    r.config = SourcePoseConfig(baseline_gain=0)                    # the length check off
    assert check(14, 1.6)[0].status == "agrees"


def _jumped(frames, from_index: int, deg: float):
    """A VIO jump: from `from_index` on the trajectory turned by `deg` about that frame's camera
    centre, so the poses after it agree with one another but not with those before."""
    c = frames[from_index].world_T_cam[:3, 3]
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    jump = np.eye(4)
    jump[:3, :3] = cv2.Rodrigues(np.radians(deg) * axis)[0]
    jump[:3, 3] = c - jump[:3, :3] @ c
    for f in frames[from_index:]:
        f.world_T_cam = jump @ f.world_T_cam
    return frames


@pytest.mark.parametrize("method", ["pnp", "epipolar"])
def test_pipeline_keeps_exact_poses_and_the_keyframes_own(room, model, method):
    frames = [room.read(i) for i in range(len(room))]

    def run(fs, refine: bool):
        pipe = DepthPipeline(model, "no-hint",
                             pose_refiner=SourcePoseRefiner(SourcePoseConfig(method=method)) if refine else None)
        return {k.frame_id: k for k in (pipe.process(f) for f in fs) if k is not None}, pipe.stats

    plain, _ = run(frames, False)
    checked, st = run(frames, True)
    # exact poses: no source is changed (the check fails for 2-3 of the 36 here, on repeated
    # textures, but the refined poses are no better and are rejected; no length is off against the
    # usual one), so the depth is the same
    assert not {"refined", "rescaled"} & set(st.source_poses) and st.source_poses["agrees"] > 20, st.source_poses
    assert checked.keys() == plain.keys()
    assert all(np.array_equal(checked[i].depth_hw, plain[i].depth_hw) for i in plain)
    assert "source_poses" in st.summary()["stages_ms"] and st.summary()["source_poses"] == st.source_poses
    bad = _jumped([room.read(i) for i in range(len(room))], 15, 3.0)
    mended, st = run(bad, True)
    assert st.source_poses.get("refined", 0) >= 2, st.source_poses
    for i, k in mended.items():
        assert np.array_equal(k.world_T_cam, bad[i].world_T_cam)     # the keyframe's own pose stays


@pytest.mark.parametrize("method", ["epipolar", "pnp"])
def test_refinement_mends_the_keyframe_after_a_pose_jump(room, model, method):
    """The first keyframe after a 3 degree jump sees all its sources through a wrong relative
    pose. With the model shipped since 2026-12-25 (run T, trained on slightly perturbed poses):
    Abs Rel .118 with exact poses, .222 through the jump (the room with the shared textures);
    "epipolar" brings it back to .091 and "pnp" (the sources' predicted depth, at 128x96 for
    256x192 images) to .158: epipolar closes at least three quarters of the gap, pnp at least half
    (61 %). The model before it (N) went .095 / .31, mended to .082 / .127: T suffers less from
    the jump and PnP, which lifts matches with that model's own depth, mends less of it."""
    frames = [room.read(i) for i in range(len(room))]
    bad = _jumped([room.read(i) for i in range(len(room))], 15, 3.0)

    def first_after_jump(fs, refiner):
        pipe = DepthPipeline(model, "no-hint", pose_refiner=refiner)
        k = next(k for k in (pipe.process(f) for f in fs) if k is not None and k.frame_id >= 15)
        return k.frame_id, depth_metrics(frames[k.frame_id].depth_hw, k.depth_hw)["abs_rel"]

    i, exact = first_after_jump(frames, None)
    j, given = first_after_jump(bad, None)
    k, mended = first_after_jump(bad, SourcePoseRefiner(SourcePoseConfig(method=method)))
    assert i == j == k
    assert given > 1.5 * exact, (exact, given)
    share = {"epipolar": 0.25, "pnp": 0.5}[method]          # of the gap left
    assert mended - exact < share * (given - exact), (exact, given, mended)


def test_eval_model_refine_poses_reports_what_it_did(room, tmp_path, capsys):
    """`eval model --refine-poses [pnp|epipolar]` names the method and counts each source's outcome;
    `--record` (the default pipeline's figures) refuses it."""
    from edge_app.cli import main
    out = tmp_path / "e.json"
    assert main(["eval", "model", "-q", "--dataset", str(room.path), "--modes", "no-hint", "--frames", "20",
                 "--refine-poses", "epipolar", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["refine_poses"] == "epipolar"
    counts = got["results"][0]["source_poses"]
    assert counts["agrees"] >= 10 and sum(counts.values()) == 4 * got["results"][0]["keyframes"]
    assert main(["eval", "model", "-q", "--dataset", str(room.path), "--modes", "no-hint", "--refine-poses",
                 "--record", "x"]) != 0
    assert "default pipeline's figures: leave --refine-poses out" in capsys.readouterr().err


def test_bench_pipeline_times_the_optional_stages_against_edge_int8(room, tmp_path):
    """`bench pipeline --refine-poses M --map-scale` adds edge int8 with the source-pose check and
    edge int8 scaled to the map as variants, each with its stage and its ratio to edge int8."""
    from edge_app.cli import main
    out = tmp_path / "b.json"
    assert main(["bench", "pipeline", "-q", "--dataset", str(room.path), "--repeats", "1", "--no-landmarks",
                 "--refine-poses", "epipolar", "--map-scale", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    base = r["variants"]["edge-int8"]
    for name, stage, ratio in (("edge-int8-poses-epipolar", "source_poses", "poses_refined_over_given"),
                               ("edge-int8-map-scale", "map_scale", "map_scale_over_plain")):
        v = r["variants"][name]
        assert v["stages_ms"][stage] > 0 and stage not in base["stages_ms"], name
        assert r[ratio] == round(v["per_keyframe_ms"] / base["per_keyframe_ms"], 3), name


@pytest.mark.parametrize("n_features", [1500, 1000])
def test_landmarks_take_the_checks_features_when_made_alike(room, model, monkeypatch, n_features):
    """The keyframe's ORB features are extracted once for the source-pose check and the landmarks
    when both use the same feature settings (the default), twice otherwise."""
    import edge_app.visual_reloc as vr
    calls = []
    real = vr.extract_features
    monkeypatch.setattr(vr, "extract_features", lambda *a, **k: calls.append(1) or real(*a, **k))
    refiner = SourcePoseRefiner(SourcePoseConfig(features=vr.VisualConfig(n_features=n_features)))
    pipe = DepthPipeline(model, "no-hint", landmarks=vr.LandmarkBuilder(), pose_refiner=refiner)
    keyframes = [k for k in (pipe.process(room.read(i)) for i in range(20)) if k is not None]
    pipe.finish()
    assert keyframes and len(pipe.landmarks.landmarks.points_n3) > 100
    shared = n_features == vr.VisualConfig().n_features
    assert len(calls) == (0 if shared else pipe.stats.keyframes), (len(calls), pipe.stats.keyframes)


def test_landmarks_take_the_checks_match_with_the_keyframe_before(room, model, monkeypatch):
    """The source-pose check and the landmarks both match each keyframe with the one before it:
    matched once (`match_features`), with the same landmarks as when each matches on its own."""
    import edge_app.visual_reloc as vr
    calls = []
    real = vr.match
    monkeypatch.setattr(vr, "match", lambda *a, **k: calls.append(1) or real(*a, **k))

    def run():
        calls.clear()
        pipe = DepthPipeline(model, "no-hint", landmarks=vr.LandmarkBuilder(), pose_refiner=SourcePoseRefiner())
        for i in range(24):
            pipe.process(room.read(i))
        pipe.finish()
        checked = sum(n for s, n in pipe.stats.source_poses.items() if s != "unchecked")
        return pipe, checked, len(calls)

    pipe, checked, n_shared = run()
    assert pipe.stats.keyframes >= 4 and checked >= 4
    assert n_shared == checked, (n_shared, checked)        # none more for the landmarks
    monkeypatch.setattr(vr, "MATCHES_KEPT", 0)              # nothing kept: each matches on its own
    alone, checked_alone, n_alone = run()
    assert checked_alone == checked and n_alone == checked + alone.stats.keyframes - 1
    np.testing.assert_array_equal(pipe.landmarks.landmarks.points_n3, alone.landmarks.landmarks.points_n3)
