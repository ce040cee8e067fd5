"""The ArUco marker anchor (issue 6): pose of a marker painted onto a simulated room's wall,
alignment of a session with moved poses from it, recording in the map header and revisit
alignment through the pipeline, and the refusals."""
import numpy as np
import pytest

from edge_app.datasets import OwnSequence
from edge_app.eval_revisit import moved_frames
from edge_app.geometry import invert_T
from edge_app.marker import MARKER_META_KEY, MarkerAnchor, MarkerConfig, MarkerDetector
from edge_app.relocalise import ALIGNMENT_META_KEY, alignment_error
from sim.marker import find_marker_spot, marker_texture, paint_marker, place_on_surface

CFG = MarkerConfig(size_m=0.40, marker_id=7)


def _rot_z(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


SESSION_T_MAP = _rot_z(140.0) @ np.array([[1, 0, 0, 1.7], [0, 1, 0, -2.2], [0, 0, 1, 0.4], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def marked(tmp_path_factory):
    """40 frames of a room with a 40 cm marker (id 7) stuck on a flat surface 1.0-2.2 m from
    one of the cameras, and the marker's true pose."""
    from sim.scene import generate_scene
    d = tmp_path_factory.mktemp("marked") / "seq"
    # 512x384: markers are found in the camera's full-resolution frames (the model sees 256x192)
    generate_scene(d, seed=5151, frames=40, size_wh=(512, 384), fps=10, progress=False)
    seq = OwnSequence(d)
    frames = [seq.read(i) for i in range(len(seq))]
    i, uv = find_marker_spot(frames, (1.0, 2.2))
    world_T_marker = place_on_surface(frames[i].depth_hw, frames[i].K_33, frames[i].world_T_cam, uv)
    tex = marker_texture(CFG.dictionary, 7)
    return seq, [paint_marker(f, world_T_marker, CFG.size_m, tex) for f in frames], world_T_marker


def test_marker_pose_from_painted_frames(marked):
    _, frames, truth = marked
    anchor = MarkerAnchor(CFG)
    seen = sum(anchor.observe(f.rgb_hw3, f.K_33, f.world_T_cam) for f in frames)
    assert seen >= 5                                 # it is visible in several frames
    e = anchor.estimate(7)
    assert e is not None and e["observations"] >= CFG.min_observations
    shift, rot = alignment_error(e["world_T_marker"], truth)
    assert shift < 0.01 and rot < 1.0, (shift, rot)
    # a frame without the marker yields nothing
    assert MarkerDetector(CFG).detect(np.full((192, 256, 3), 128, np.uint8), frames[0].K_33) == []


def test_alignment_of_a_moved_session_from_the_marker(marked):
    _, frames, _ = marked
    first = MarkerAnchor(CFG)
    for f in frames[:20]:
        first.observe(f.rgb_hw3, f.K_33, f.world_T_cam)
    stored = first.records()
    assert list(stored) == ["7"] and stored["7"]["size_m"] == 0.40
    second = MarkerAnchor(CFG)
    for f in moved_frames(frames[:20], SESSION_T_MAP):
        second.observe(f.rgb_hw3, f.K_33, f.world_T_cam)
    a = second.alignment_to(stored)
    assert a is not None and a["marker_id"] == 7
    shift, rot = alignment_error(a["map_T_session"], invert_T(SESSION_T_MAP),
                                 np.array([f.world_T_cam[:3, 3] for f in frames]))
    assert shift < 0.02 and rot < 1.0, (shift, rot)
    # a stored marker of another size is another marker: not used
    other = {"7": {**stored["7"], "size_m": 0.16}}
    assert second.alignment_to(other) is None


def test_too_few_views_and_bad_config_are_refused(marked):
    _, frames, _ = marked
    anchor = MarkerAnchor(CFG)
    f = next(f for f in frames if MarkerDetector(CFG).detect(f.rgb_hw3, f.K_33))
    anchor.observe(f.rgb_hw3, f.K_33, f.world_T_cam)
    assert anchor.estimate(7) is None               # one view: the planar pose can flip
    with pytest.raises(ValueError, match="dictionary"):
        MarkerDetector(MarkerConfig(dictionary="DICT_NOPE"))
    with pytest.raises(ValueError, match="size"):
        MarkerDetector(MarkerConfig(size_m=0.0))


def test_revisit_aligned_by_the_stored_marker(marked, tmp_path):
    """First visit records the marker in the map header; a revisit with moved poses is
    aligned by it (not by geometry), gets hints, and saves the alignment record."""
    from edge_app.depth_model import DepthModel
    from edge_app.map_store import MapStore
    from edge_app.run import run_session
    seq, frames, _ = marked
    model = DepthModel(precision="int8")
    store = MapStore(tmp_path / "maps")
    run_session(frames[:24], model, "incremental", "room", tmp_path / "a", store, marker=CFG)
    _, header = store.load("room")
    assert "7" in header["extra"][MARKER_META_KEY]
    # the revisit starts where the marker is out of view: its first keyframes wait, unfused,
    # and are predicted again with the stored hint once the marker has aligned the session
    s = run_session(moved_frames(frames[20:] + frames[:20], SESSION_T_MAP), model, "revisit", "room", tmp_path / "b",
                    store, marker=CFG, ground_truth=seq)
    r = s["relocalisation"]
    assert r["accepted"] and r["method"] == "marker" and r["last_reason"] == "aligned by marker 7"
    assert r["keyframes_to_accept"] >= 2 and r["repredicted_keyframes"] == r["keyframes_to_accept"]
    assert r["gave_up"]             # the visual and geometric aligners were cancelled at the marker's alignment
    assert len(list((tmp_path / "b" / "depth").glob("*.png"))) == s["predicted"]
    shift, rot = alignment_error(np.asarray(r["map_T_session"]), invert_T(SESSION_T_MAP),
                                 np.array([f.world_T_cam[:3, 3] for f in frames]))
    assert shift < 0.02 and rot < 1.0, (shift, rot)
    assert s["hint_coverage_mean"] > 0.1 and s["map"]["generation"] == 2
    rec = store.load("room")[1]["extra"][ALIGNMENT_META_KEY][store.session_id]
    assert rec["method"] == "marker" and rec["marker_id"] == 7
    assert "marker" in s["stages_ms"]


def test_revisit_that_ends_right_after_its_alignment_writes_the_re_predicted_keyframes(marked, tmp_path):
    """The frames stop at the one that brought the marker alignment, so the kept keyframes
    are predicted again in `finish` (not between keyframes) and written at the end: their
    depth PNGs are the new predictions, not the ones first handed out."""
    from edge_app.depth_io import read_depth_png
    from edge_app.depth_model import DepthModel
    from edge_app.map_store import MapStore
    from edge_app.run import run_session
    _, frames, _ = marked
    model = DepthModel(precision="int8")
    store = MapStore(tmp_path / "maps")
    run_session(frames[:24], model, "incremental", "room", tmp_path / "a", store, marker=CFG, log=lambda *a: None)
    aligned = []

    def log(line, *_):
        aligned.append(str(line).startswith("revisit: aligned"))

    def until_aligned(fs):
        for f in fs:
            if any(aligned):
                return
            yield f

    first = {}
    s = run_session(until_aligned(moved_frames(frames[20:] + frames[:20], SESSION_T_MAP)), model, "revisit", "room",
                    tmp_path / "b", store, marker=CFG, log=log,
                    on_keyframe=lambda kf: first.setdefault(kf.frame_id, kf.depth_hw.copy()))
    r = s["relocalisation"]
    assert r["accepted"] and r["method"] == "marker" and s["frames"] < 40
    n = r["repredicted_keyframes"]
    assert n == r["keyframes_to_accept"] >= 2 and s["stages_ms"]["revise"]["n"] == n
    written = {fid: read_depth_png(tmp_path / "b" / "depth" / f"{fid}.png") for fid in first}
    replaced = [fid for fid, d in first.items() if not np.allclose(written[fid], d, atol=2e-3)]
    assert len(replaced) == n and len(written) == s["predicted"]
