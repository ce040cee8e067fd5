"""Visual relocalisation (edge_app.visual_reloc, issue 6): the landmarks file (round trip,
damaged files refused and left as they are), alignment of the 7-Scenes revisit from landmarks
of the first visit under unknown transforms, refusal of other rooms, and the joint refinement."""
from __future__ import annotations

import numpy as np
import pytest

from edge_app.bench_reloc import gravity_up, keyframe_indices, random_session_T
from edge_app.datasets import open_sequence
from edge_app.geometry import invert_T
from edge_app.relocalise import alignment_error
from edge_app.visual_reloc import (FirstAccepted, LandmarkBuilder, LandmarkError, Landmarks, VisualAligner,
                                   VisualConfig)


def _keyframes(frames):
    idx = keyframe_indices([f.world_T_cam for f in frames])
    return [frames[i] for i in idx]


def _landmarks(frames) -> Landmarks:
    b = LandmarkBuilder()
    for f in _keyframes(frames):
        b.add_keyframe(f.rgb_hw3, f.K_33, f.world_T_cam)
    return b.landmarks


def _align(landmarks, frames, session_T_map=None, config=VisualConfig()):
    """Observe the keyframes of `frames` (poses moved by session_T_map) until accepted."""
    al = VisualAligner(landmarks, config)
    b = LandmarkBuilder()
    for f in _keyframes(frames):
        T = f.world_T_cam if session_T_map is None else session_T_map @ f.world_T_cam
        al.observe(b.add_keyframe(f.rgb_hw3, f.K_33, T))
        if al.done:
            break
    return al


@pytest.fixture(scope="module")
def kitchen(seven_scenes_path):
    seq = open_sequence(seven_scenes_path)
    first = [seq.read(i) for i in range(100)]
    revisit = [seq.read(i) for i in range(100, 200)]
    return {"landmarks": _landmarks(first), "first": first, "revisit": revisit,
            "up": gravity_up([f.world_T_cam for f in first + revisit])}


@pytest.fixture(scope="module")
def other_rooms(tmp_path_factory):
    """Ten synthetic rooms (30 frames each): places the kitchen is not."""
    from sim.scene import generate_scene
    root = tmp_path_factory.mktemp("visual_rooms")
    rooms = []
    for seed in range(20, 30):
        generate_scene(root / f"r{seed}", seed, 30, size_wh=(256, 192), fps=10, progress=False)
        seq = open_sequence(root / f"r{seed}")
        rooms.append([seq.read(i) for i in range(len(seq))])
    return rooms


# ---------------------------------------------------------------- file
def _some_landmarks(n=50, seed=0) -> Landmarks:
    rng = np.random.default_rng(seed)
    return Landmarks(rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 32), dtype=np.uint8))


def test_landmarks_round_trip_and_merge(tmp_path):
    lm = _some_landmarks()
    lm.save(tmp_path / "landmarks.npz")
    back = Landmarks.load(tmp_path / "landmarks.npz")
    assert np.array_equal(back.points_n3, lm.points_n3) and np.array_equal(back.desc_n32, lm.desc_n32)
    assert not list(tmp_path.glob("*.new"))
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    merged = lm.merged(lm.transformed(T), max_n=70)
    assert len(merged) == 70                                  # the oldest 30 dropped
    assert np.allclose(merged.points_n3[-1], lm.points_n3[-1] + [1, 2, 3])


@pytest.mark.parametrize("damage", ["truncated", "flipped", "version", "garbage"])
def test_damaged_landmarks_are_refused_and_left_as_they_are(tmp_path, damage):
    import io
    path = tmp_path / "landmarks.npz"
    data = _some_landmarks().to_bytes()
    if damage == "truncated":
        data = data[:len(data) // 2]
    elif damage == "flipped":                # a flipped bit inside the points: only the checksum sees it
        z = dict(np.load(io.BytesIO(data)))
        z["points_n3"] = z["points_n3"].copy()
        z["points_n3"].view(np.uint8)[5] ^= 1
        buf = io.BytesIO()
        np.savez(buf, **z)
        data = buf.getvalue()
    elif damage == "version":
        z = dict(np.load(io.BytesIO(data)))
        z["version"] = np.array(99, np.int32)
        buf = io.BytesIO()
        np.savez(buf, **z)
        data = buf.getvalue()
    else:
        data = b"not a landmarks file at all"
    path.write_bytes(data)
    want = {"truncated": "not a readable", "flipped": "checksum", "version": "version 99",
            "garbage": "not a readable"}[damage]
    with pytest.raises(LandmarkError, match=want):
        Landmarks.load(path)
    assert path.read_bytes() == data


def test_store_keeps_landmarks_beside_the_map(tmp_path):
    from edge_app.map_store import MapStore
    from edge_app.tsdf_map import TsdfMap
    store = MapStore(tmp_path / "maps")
    store.save("room", TsdfMap())
    assert store.load_landmarks("room") is None               # none yet: not an error
    store.save_landmarks("room", _some_landmarks())
    assert len(store.load_landmarks("room")) == 50
    (store.folder("room") / "landmarks.npz").write_bytes(b"junk")
    with pytest.raises(LandmarkError):
        store.load_landmarks("room")


# ---------------------------------------------------------------- real data
def test_kitchen_revisit_aligns_from_landmarks_under_unknown_transforms(kitchen):
    """Landmarks of frames 0-99 (first visit, its own poses); frames 100-199 with poses moved
    by 10 random transforms (up to 180 deg about gravity, 30 deg tilt, 3 m): accepted within
    5 cm / 2 deg at least 9 times of 10, from the first two keyframes (measured: 10/10, 2.3 cm
    / 1.1 deg, about 0.1 s; no predicted depth involved)."""
    assert len(kitchen["landmarks"]) > 1000
    good = 0
    for s in np.random.SeedSequence(7).spawn(10):
        S = random_session_T(np.random.default_rng(s), kitchen["up"])
        al = _align(kitchen["landmarks"], kitchen["revisit"], S)
        if al.accepted is None:
            continue
        centres = np.array([(S @ f.world_T_cam)[:3, 3] for f in kitchen["revisit"]])
        e_m, e_deg = alignment_error(al.accepted.map_T_session, invert_T(S), centres)
        good += e_m <= 0.05 and e_deg <= 2.0
        assert al.accepted.keyframes <= 4 and al.accepted.inliers >= VisualConfig().min_inliers
    assert good >= 9


def test_other_rooms_are_refused_against_the_kitchen_and_the_kitchen_against_them(kitchen, other_rooms):
    for room in other_rooms:
        al = _align(kitchen["landmarks"], room)
        assert al.accepted is None, al.attempts[-1].reason
        assert max(a.inliers for a in al.attempts) < VisualConfig().min_inliers
    for room in other_rooms[:3]:
        al = _align(_landmarks(room), kitchen["revisit"])
        assert al.accepted is None, al.attempts[-1].reason


@pytest.fixture(scope="module")
def kitchen_map(seven_scenes_path):
    """A stored TSDF of the first visit (ground-truth depth of every 2nd frame of 0-99)."""
    from edge_app.bench_reloc import build_map, load_views
    return build_map(*load_views(open_sequence(seven_scenes_path), range(0, 100, 2)))


def test_surface_check_sees_a_wrong_transform_through_the_maps_shape(kitchen, kitchen_map):
    """The session's own landmarks against a stored TSDF (ground-truth depth of frames 0-99):
    at the true transform their median depth ratio to its surfaces is ~1 (measured 1.05; only
    0.44 agree within 5 cm + 3 %: ORB corners sit on depth edges); shifted 60 cm along
    the view and turned 10 deg, the ratio is far off, and a candidate there is refused."""
    from edge_app.geometry import rotation_about
    tsdf = kitchen_map
    al = VisualAligner(kitchen["landmarks"], stored_map=tsdf)
    b = LandmarkBuilder()
    for f in _keyframes(kitchen["revisit"])[:2]:
        al.observe(b.add_keyframe(f.rgb_hw3, f.K_33, f.world_T_cam))
    assert al.accepted is not None, al.attempts[-1].reason
    n, agree, behind, ratio = al.surface_check(np.eye(4))
    assert n >= 50 and 0.93 < ratio < 1.1 and agree > 0.3, (n, agree, behind, ratio)
    wrong = np.eye(4)
    wrong[:3, :3] = rotation_about(np.array([0, 1.0, 0]), np.radians(10))
    wrong[:3, 3] = kitchen["revisit"][0].world_T_cam[:3, 2] * 0.6       # 60 cm along the first view
    n_w, agree_w, _, ratio_w = al.surface_check(wrong)
    lo, hi = VisualConfig().verify_ratio_range
    assert agree_w < agree / 2 and not lo <= ratio_w <= hi, (agree_w, ratio_w)


def test_visual_attempts_in_the_landmark_worker_give_the_verdicts_of_the_attempts_in_line(kitchen, seven_scenes_path):
    """The pipeline's default (`landmarks_alongside`): before an alignment, each keyframe's
    landmarks and the visual aligner's attempt on them (with its check against the stored map)
    run in the landmark worker after the keyframe's depth, not in the pipeline's thread. The
    attempts, verdicts and transforms are those of the attempts in line before the depth;
    the acceptance takes effect in the pipeline's thread when its job has ended, at the same
    keyframe as in line or later, and the keyframes before it are predicted again."""
    import threading
    from edge_app.bench_reloc import build_map, load_views
    from edge_app.depth_model import DepthModel
    from edge_app.eval_revisit import moved_frames
    from edge_app.pipeline import DepthPipeline

    class Recording(VisualAligner):
        def observe(self, features):
            self.threads.append(threading.current_thread())
            return super().observe(features)
    model = DepthModel(threads=2)
    S = random_session_T(np.random.default_rng(5), kitchen["up"])
    frames = moved_frames(kitchen["revisit"][:80], S)
    runs = {}
    for alongside in (False, True):
        stored = build_map(*load_views(open_sequence(seven_scenes_path), range(0, 100, 2)))
        visual = Recording(kitchen["landmarks"], stored_map=stored)
        visual.threads = []
        pipe = DepthPipeline(model, "revisit", tsdf=stored, aligner=FirstAccepted(visual), landmarks=LandmarkBuilder(),
                             landmarks_alongside=alongside)
        for f in frames:
            pipe.process(f)
        pipe.finish()
        runs[alongside] = pipe, visual
    (line, vl), (bg, vb) = runs[False], runs[True]
    assert line.aligned_by == bg.aligned_by == "visual", [a.reason for a in vb.attempts]
    assert set(vl.threads) == {threading.main_thread()}
    assert vb.threads and threading.main_thread() not in vb.threads
    assert [(a.accepted, a.reason, a.keyframes) for a in vb.attempts] == \
        [(a.accepted, a.reason, a.keyframes) for a in vl.attempts]
    for a, c in zip(vb.attempts, vl.attempts):
        np.testing.assert_allclose(a.map_T_session, c.map_T_session, atol=1e-9)
        assert (a.surface_ratio, a.surface_samples) == (c.surface_ratio, c.surface_samples)
    assert bg.aligned_at_keyframe >= line.aligned_at_keyframe
    assert bg.repredicted == bg.aligned_at_keyframe and line.repredicted == line.aligned_at_keyframe
    np.testing.assert_allclose(bg.map_T_session, line.map_T_session, atol=1e-9)
    assert bg.stats.summary()["stages_ms"]["visual"]["n"] == len(vb.threads) == len(vb.attempts)


def test_a_visual_attempt_cancelled_while_it_runs_is_recorded_not_accepted(kitchen, kitchen_map):
    """Another aligner accepts (and cancels this one) from another thread while an attempt
    that would accept is being checked: it is recorded as stopped, and nothing more is made."""
    class CancelledDuringCheck(VisualAligner):
        def surface_check(self, *a, **k):
            self.cancel()
            return super().surface_check(*a, **k)
    al = CancelledDuringCheck(kitchen["landmarks"], stored_map=kitchen_map)
    b = LandmarkBuilder()
    feats = [b.add_keyframe(f.rgb_hw3, f.K_33, f.world_T_cam) for f in _keyframes(kitchen["revisit"])[:6]]
    for x in feats:
        al.observe(x)
    assert al.accepted is None and al.gave_up
    last = al.attempts[-1]
    assert last.reason.startswith("stopped: no alignment needed any more (it would have been: accepted"), last.reason
    assert al.observe(feats[-1]) is None and len(al.attempts) == al.keyframes_seen


def test_first_accepted_takes_the_visual_alignment_and_reports_the_method(kitchen):
    class Never:
        accepted, gave_up, attempts, time_s, keyframes_seen, done = None, False, [], 0.0, 0, False

        def add_keyframe(self, *a):
            return None

    fa = FirstAccepted(VisualAligner(kitchen["landmarks"]), Never())
    b = LandmarkBuilder()
    for f in _keyframes(kitchen["revisit"])[:3]:
        fa.observe(b.add_keyframe(f.rgb_hw3, f.K_33, f.world_T_cam))
    assert fa.accepted is not None and fa.accepted_by == "visual" and not fa.gave_up


def test_joint_refinement_recovers_a_perturbed_transform():
    """Synthetic correspondences seen by three cameras: Gauss-Newton from a pose 3 cm / 2 deg
    off lands on the true one."""
    from edge_app.visual_reloc import _FrameMatches, _se3_exp
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    true_S_M = _se3_exp(np.array([0.1, -0.2, 0.3, 0.5, -0.4, 0.2]))     # session_T_map
    al = VisualAligner(Landmarks())
    masks = []
    for k in range(3):
        s_T_c = np.eye(4)
        s_T_c[:3, 3] = [0.3 * k, 0, 0]
        c_T_m = invert_T(s_T_c) @ true_S_M
        Xc = np.c_[rng.uniform(-1, 1, (80, 2)), rng.uniform(1.5, 4, 80)]
        Xm = (invert_T(c_T_m) @ np.c_[Xc, np.ones(80)].T).T[:, :3]
        uv = (Xc @ K.T)[:, :2] / Xc[:, 2:]
        al.frames.append(_FrameMatches(s_T_c, K, uv + rng.normal(0, 0.3, uv.shape), Xm))
        masks.append(np.ones(80, bool))
    start = _se3_exp(np.array([0.02, 0.02, -0.02, 0.03, 0.0, -0.01])) @ true_S_M
    est = al._refine(start, masks)
    e_m, e_deg = alignment_error(invert_T(est), invert_T(true_S_M), np.zeros((1, 3)))
    assert e_m < 0.005 and e_deg < 0.1


def test_revisit_session_relocalises_from_landmarks_end_to_end(kitchen, tmp_path):
    """run_session: a first visit (frames 0-99, incremental, shipped model) stores the map and
    its landmarks; the moved revisit (frames 100-199) is aligned by them within 5 cm / 2 deg
    at its second or third predicted keyframe (the attempt on the first one's landmarks,
    with its check against the stored map, runs in the landmark worker after that keyframe's
    depth and lands when it ends: on this replay's back-to-back frames after the second
    keyframe or before it, as the machine allows; the keyframes before are predicted again
    with the stored map's hint), records the alignment with its method in the map header,
    adds its landmarks and gets hints (the Abs Rel against the aligned revisit is `eval
    revisit`'s measurement: 10/10 within 1.1 %)."""
    from edge_app.depth_model import DepthModel
    from edge_app.eval_revisit import moved_frames
    from edge_app.map_store import MapStore
    from edge_app.relocalise import ALIGNMENT_META_KEY
    from edge_app.run import run_session
    model = DepthModel(threads=2)
    store = MapStore(tmp_path / "maps")
    run_session(kitchen["first"], model, "incremental", "kitchen", tmp_path / "a", store, log=lambda *a: None)
    n_first = len(store.load_landmarks("kitchen"))
    assert n_first > 1000
    S = random_session_T(np.random.default_rng(3), kitchen["up"])
    r = run_session(moved_frames(kitchen["revisit"], S), model, "revisit", "kitchen", tmp_path / "b", store,
                    log=lambda *a: None)
    rel = r["relocalisation"]
    assert rel["accepted"] and rel["method"] == "visual" and rel["keyframes_to_accept"] in (1, 2)
    assert rel["repredicted_keyframes"] == rel["keyframes_to_accept"]
    first = next(a for a in rel["attempt_log"] if a["kind"] == "visual" and a["accepted"])
    # the landmarks of the first predicted keyframe gave it (the revisit's first keyframe has
    # no sources yet: observed, not predicted)
    assert first["keyframes"] == 2
    assert rel["last_reason"] == next(a["reason"] for a in rel["attempt_log"] if a["accepted"] and a["kind"] == "visual")
    centres = np.array([(S @ f.world_T_cam)[:3, 3] for f in kitchen["revisit"]])
    e_m, e_deg = alignment_error(np.asarray(rel["map_T_session"]), invert_T(S), centres)
    assert e_m <= 0.05 and e_deg <= 2.0, (e_m, e_deg)
    _, header = store.load("kitchen")
    rec = header["extra"][ALIGNMENT_META_KEY][store.session_id]
    assert rec["method"] == "visual" and rec["inliers"] >= VisualConfig().min_inliers
    assert len(store.load_landmarks("kitchen")) > n_first
    assert r["hint_coverage_mean"] > 0.2


def test_a_kept_match_is_served_again_and_keeps_no_keyframe_alive():
    """`match_features` serves the same pair and ratio from the query's keyframe, matches again
    for another ratio, and holds the other keyframe only weakly (every keyframe would otherwise
    keep all the ones before it alive through its sources)."""
    import gc
    import weakref
    from edge_app.visual_reloc import FrameFeatures, match, match_features
    rng = np.random.default_rng(0)
    desc = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    near = desc ^ (rng.random(desc.shape) < 0.02).astype(np.uint8)      # ~5 of 256 bits flipped
    pts = rng.uniform(0, 600, (300, 2)).astype(np.float32)
    a, b = (FrameFeatures(pts, d, np.eye(3), np.eye(4)) for d in (desc, near))
    m = match_features(b, a, 0.8)
    assert len(m) > 250 and np.array_equal(m, match(near, desc, 0.8))
    assert match_features(b, a, 0.8) is m and not m.flags.writeable
    assert match_features(b, a, 0.7) is not m
    gone = weakref.ref(a)
    del a
    gc.collect()
    assert gone() is None
