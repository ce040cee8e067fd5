"""The pipeline modes end to end on a small synthetic room with the shipped model (onnxruntime):
outputs, metrics, the saved map, revisit hints from the first keyframe, offline vs incremental,
tracking loss, and the CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest

from edge_app.datasets import OwnSequence
from edge_app.depth_io import read_depth_png
from edge_app.depth_model import DEFAULT_MODEL_DIR, DepthModel
from edge_app.map_store import MapStore
from edge_app.metrics import DEPTH_KEYS
from edge_app.pipeline import DepthPipeline
from edge_app.run import run_session
from tests.conftest import render_room


def _frames(seq):
    return [seq.read(i) for i in range(len(seq))]


@pytest.mark.parametrize("mode", ["incremental", "no-hint", "offline"])
def test_mode_writes_outputs_metrics_and_map(room, model, mode, tmp_path):
    store = MapStore(tmp_path / "maps")
    out = tmp_path / "out"
    s = run_session(_frames(room), model, mode, "room", out, store, ground_truth=room)
    pngs = sorted((out / "depth").glob("*.png"))
    assert s["predicted"] == len(pngs) >= 5
    d = read_depth_png(pngs[0])
    assert d.shape == (96, 128) and (d > 0).all()
    K = json.loads((out / "depth" / "intrinsics.json").read_text())
    assert K["width"] == 128 and K["height"] == 96 and len(K["frames"]) == len(pngs)
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(DEPTH_KEYS) <= set(metrics) and metrics["frames"] == len(pngs)   # the keys of `eval depth`
    timings = json.loads((out / "timings.json").read_text())
    for stage in ("decode", "keyframe", "predict", "fusion", "save"):
        assert timings["stages_ms"][stage]["median"] >= 0, stage
    # offline's pass 2 reuses pass 1's encoder features: the encoder is timed in pass 1 only
    enc = timings["pass1"]["stages_ms"] if mode == "offline" else timings["stages_ms"]
    assert enc["encoder"]["n"] >= len(pngs)
    assert "encoder" not in timings["stages_ms"] or mode != "offline"
    assert ("hint_render" in timings["stages_ms"]) == (mode != "no-hint")
    assert timings["per_keyframe_ms"]["n"] == len(pngs)
    m, header = store.load("room")                  # saved and reloadable
    assert m.num_blocks > 0 and header["model_id"] == model.model_id
    assert (out / "mesh.ply").stat().st_size > 1000


def test_revisit_hints_from_the_first_keyframe_and_saves_back(room, model, tmp_path):
    store = MapStore(tmp_path / "maps")
    frames = _frames(room)
    run_session(frames, model, "incremental", "room", tmp_path / "a", store)
    gen1 = store.info("room")["generation"]
    stored, _ = store.load("room")
    pipe = DepthPipeline(model, "revisit", tsdf=stored)
    first = next(k for k in (pipe.process(f) for f in frames[20:]) if k is not None)
    assert first.hint_coverage > 0.5                # the stored map gives hints at once
    fresh = DepthPipeline(model, "incremental")
    first_inc = next(k for k in (fresh.process(f) for f in frames[20:]) if k is not None)
    assert first_inc.hint_coverage == 0.0
    s = run_session(frames[20:], model, "revisit", "room", tmp_path / "b", store, relocalise=False)
    assert s["map"]["generation"] == gen1 + 1 and "relocalisation" not in s
    with pytest.raises(ValueError, match="no stored map"):
        run_session(frames, model, "revisit", "elsewhere", tmp_path / "c", store)


@pytest.fixture(scope="module")
def revisit_room(model, tmp_path_factory):
    """(frames, store): room 31337 with procedural textures (the same with and without
    ../shared/data) and its incremental map stored as "room"; tests load a fresh copy."""
    empty = tmp_path_factory.mktemp("no_textures")
    frames = _frames(render_room(tmp_path_factory, 31337, textures_dir=empty))
    store = MapStore(tmp_path_factory.mktemp("maps"))
    run_session(frames, model, "incremental", "room", tmp_path_factory.mktemp("a"), store, log=lambda *a: None)
    return frames, store


def _loose_aligner(stored, background: bool):
    """A geometric aligner for the flow tests below, not the acceptance thresholds
    (`bench_reloc` measures those): no confirmation is asked for, and the RMSE and agreement
    limits are loosened for predicted depth (room 31337: 1.64 cm, 0.81 against 1.5 cm, 0.85)."""
    from edge_app.relocalise import RelocConfig, Relocaliser, RevisitAligner
    cfg = RelocConfig(confirm_keyframes=0, max_rmse_m=0.025, min_visible_agree=0.7)
    return RevisitAligner(Relocaliser(stored, cfg), background=background)


def test_revisit_aligned_by_a_background_attempt_that_ends_with_the_session(model, revisit_room):
    """Geometric relocalisation in the background (`run`'s default): the session's frames run
    out while the attempt started at its 3rd keyframe is in flight. `finish` waits for it; it
    accepts, and the kept keyframes are predicted again with the stored map's hint (`revised`)
    and fused into the stored map."""
    from edge_app.relocalise import RelocConfig, alignment_error
    frames, store = revisit_room
    stored, _ = store.load("room")
    aligner = _loose_aligner(stored, background=True)
    pipe = DepthPipeline(model, "revisit", tsdf=stored, aligner=aligner)
    for f in frames[20:]:
        pipe.process(f)
    kept = [k for k, _ in pipe.pending]
    assert len(kept) == aligner.keyframes_seen == RelocConfig().first_attempt_keyframes
    assert aligner.in_flight and pipe.map_T_session is None and not pipe.revised
    fused_before = stored.frames_integrated
    pipe.finish()
    assert not aligner.in_flight and aligner.accepted is not None, [a.reason for a in aligner.attempts]
    assert pipe.aligned_by == "geometry" and not pipe.relocalisation_failed
    # the revisit shares the map's world; registered from 3 keyframes of predicted depth (seen: 7.7 cm, 2.2 deg)
    shift_m, rot_deg = alignment_error(pipe.map_T_session, np.eye(4), np.array([k.world_T_cam[:3, 3] for k in kept]))
    assert shift_m < 0.2 and rot_deg < 3.0, (shift_m, rot_deg)
    assert [r.frame_id for r in pipe.revised] == [k.frame_id for k in kept]
    assert all(r.hint_coverage > 0.5 and k.hint_coverage == 0.0 for r, k in zip(pipe.revised, kept))
    assert stored.frames_integrated == fused_before + len(kept)


def test_a_second_ctrl_c_drops_the_alignment_attempt_in_flight_and_still_saves(model, revisit_room, tmp_path):
    """`run` interrupted (Ctrl-C) while a geometric attempt runs in the background: it says it
    waits for that attempt (an alignment would still save the session into the stored map), and
    a second Ctrl-C drops the attempt instead of interrupting the save: the outputs and the
    session's own mesh are written and the stored map is left as it was."""
    import shutil
    import signal
    frames, store = revisit_room
    maps = MapStore(tmp_path / "maps")
    shutil.copytree(store.root / "room", maps.root / "room")
    before = maps.info("room")
    handler = signal.getsignal(signal.SIGINT)     # Python's own, or SIG_IGN where started in the background

    def interrupted():
        yield from frames[20:]          # the attempt started at the 3rd keyframe is still running here
        raise KeyboardInterrupt
    lines = []

    def log(msg):
        lines.append(msg)
        if msg.startswith("revisit: waiting for the alignment attempt in flight"):
            signal.raise_signal(signal.SIGINT)      # the second Ctrl-C
    s = run_session(interrupted(), model, "revisit", "room", tmp_path / "b", maps, landmarks=False, log=log)
    assert s["interrupted"] and "interrupted again: the alignment attempt in flight is dropped" in lines, lines
    r = s["relocalisation"]
    assert not r["accepted"] and r["attempt_log"] and r["attempt_log"][-1]["reason"].startswith("stopped"), r
    assert len(list((tmp_path / "b" / "depth").glob("*.png"))) == s["predicted"] >= 3
    assert (tmp_path / "b" / "mesh.ply").stat().st_size > 1000
    assert maps.info("room")["generation"] == before["generation"]
    assert signal.getsignal(signal.SIGINT) is handler        # given back as it was


def test_keyframes_kept_before_the_alignment_are_predicted_again_between_keyframes(model, revisit_room):
    """The attempt at the 3rd keyframe accepts in line. By default none of the 3 kept keyframes
    is predicted again in that keyframe: one is in each following frame that brings no keyframe
    work, none in a keyframe, and `finish` does what is left. `revise_in_line` does all 3 in
    the accepting keyframe (the old behaviour). The first one sees the same map either way (the
    frame after the acceptance is no keyframe here), so its depth is the same."""
    frames, store = revisit_room
    runs = {}
    for in_line in (False, True):
        stored, _ = store.load("room")
        pipe = DepthPipeline(model, "revisit", tsdf=stored, aligner=_loose_aligner(stored, background=False),
                             revise_in_line=in_line)
        log = []            # per frame: (a keyframe came out, revised so far, waiting for it)
        # frames 20-31 (the attempt accepts at frame 30), then 0-19: the jump back brings a
        # keyframe while kept keyframes still wait to be predicted again
        for f in frames[20:32] + frames[:20]:
            kf = pipe.process(f)
            log.append((kf is not None, len(pipe.revised), pipe.revisions_due))
        pipe.finish()
        runs[in_line] = pipe, log
    pipe, log = runs[False]
    pipe_line, log_line = runs[True]
    assert pipe.aligned_by == pipe_line.aligned_by == "geometry" and pipe.aligned_at_keyframe == 3
    n = pipe.aligned_at_keyframe
    at = next(i for i, (is_kf, _, due) in enumerate(log) if due)      # the accepting keyframe
    assert log[at][0] and log[at][1:] == (0, n)
    assert log_line[at] == (True, n, 0)                                 # in line: all at once
    assert not log[at + 1][0]
    assert any(is_kf and due for (_, _, due), (is_kf, _, _) in zip(log[at:], log[at + 1:])), log
    for (_, done, due), (is_kf, done_next, due_next) in zip(log[at:], log[at + 1:]):
        assert done_next + due_next == n
        assert done_next == (done if is_kf or not due else done + 1), log
    assert pipe.repredicted == pipe_line.repredicted == n == len(pipe.revised) == len(pipe_line.revised)
    assert [r.frame_id for r in pipe.revised] == [r.frame_id for r in pipe_line.revised]
    assert pipe.stats.summary()["stages_ms"]["revise"]["n"] == n
    np.testing.assert_allclose(pipe.revised[0].depth_hw, pipe_line.revised[0].depth_hw, rtol=1e-5)
    assert all(r.hint_coverage > 0.5 for r in pipe.revised)
    assert pipe.tsdf.frames_integrated == pipe_line.tsdf.frames_integrated


def test_revisit_of_another_room_is_refused_and_leaves_the_stored_map(room, model, tmp_path):
    """Relocalising (the default for revisit) a different room against the stored map: no
    alignment is accepted, nothing is fused into or saved over the stored map, no hint is
    used, and the session's own outputs and mesh are still written."""
    from sim.scene import generate_scene
    other_dir = tmp_path / "other"
    generate_scene(other_dir, seed=31338, frames=40, size_wh=(256, 192), fps=10, progress=False)
    store = MapStore(tmp_path / "maps")
    run_session(_frames(room), model, "incremental", "room", tmp_path / "a", store)
    before = store.info("room")
    s = run_session(_frames(OwnSequence(other_dir)), model, "revisit", "room", tmp_path / "b", store)
    r = s["relocalisation"]
    assert not r["accepted"] and r["map_T_session"] is None and r["last_reason"]
    assert s["map"] == {} and s["hint_coverage_mean"] == 0.0
    after = store.info("room")
    assert after["generation"] == before["generation"] and after["updated_utc"] == before["updated_utc"]
    assert s["predicted"] >= 3 and len(list((tmp_path / "b" / "depth").glob("*.png"))) == s["predicted"]
    assert (tmp_path / "b" / "mesh.ply").stat().st_size > 1000
    assert json.loads((tmp_path / "b" / "timings.json").read_text())["relocalisation"]["accepted"] is False


def test_offline_differs_from_incremental(room, model, tmp_path):
    store = MapStore(tmp_path / "maps")
    res = {}
    for mode in ("incremental", "offline"):
        run_session(_frames(room), model, mode, mode, tmp_path / mode, store)
        res[mode] = {p.name: read_depth_png(p) for p in (tmp_path / mode / "depth").glob("*.png")}
    common = sorted(set(res["incremental"]) & set(res["offline"]))
    assert len(common) >= 5
    diff = [np.abs(res["incremental"][k] - res["offline"][k]).mean() for k in common]
    assert max(diff) > 1e-3


def test_tracking_loss_is_counted_and_clears_the_buffer(room, model):
    frames = _frames(room)
    for f in frames[10:42]:
        f.world_T_cam = None
    pipe = DepthPipeline(model, "incremental")
    out = [pipe.process(f) for f in frames]
    st = pipe.stats
    assert st.no_pose == 30 and st.buffer_cleared == 1
    assert any(k is not None for k in out[:10])
    nan_pose = _frames(room)[0]
    nan_pose.world_T_cam = np.full((4, 4), np.nan)
    assert DepthPipeline(model).process(nan_pose) is None


def test_cli_run_replay(room, tmp_path):
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "run", "--source", f"replay:{room.path}",
                        "--mode", "incremental", "--location", "room", "--out", str(tmp_path / "o"),
                        "--maps", str(tmp_path / "maps"), "--frames", "20", "-q"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "per keyframe" in r.stdout and "Abs Rel" in r.stdout
    bad = subprocess.run([sys.executable, "-m", "edge_app.cli", "run", "--source", "oak", "--location", "x",
                          "--out", str(tmp_path / "p"), "--maps", str(tmp_path / "maps")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "OAK" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "edge_app.cli", "run", "--source", f"replay:{room.path}",
                          "--location", "../x", "--out", str(tmp_path / "p"), "--maps", str(tmp_path / "maps")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "location" in bad.stderr.lower()


def test_eval_model_scores_every_mode(room, tmp_path):
    """`eval model` runs the four modes through run_session; revisit reuses the incremental map."""
    from edge_app.model_eval import evaluate_modes, format_modes_table
    model = DepthModel(precision="int8")
    res = evaluate_modes(room, model, ["no-hint", "incremental", "revisit", "offline"], frames=30,
                         out_dir=tmp_path)
    assert [r["mode"] for r in res] == ["no-hint", "incremental", "revisit", "offline"]
    assert res[0]["hint_coverage"] == 0 and res[2]["hint_coverage"] > 0.5 and res[3]["hint_coverage"] > 0.5
    for r in res:
        assert r["mean"]["frames"] == r["keyframes"] >= 3 and r["per_keyframe_ms"] > 0
    assert json.loads((tmp_path / "revisit" / "metrics.json").read_text())["frames"] == res[2]["keyframes"]
    assert "offline" in format_modes_table(res)
    # per keyframe: the scored frames, which split into parts whose frame-weighted means are the mode's
    from edge_app.model_eval import format_split_table, split_by_keyframes
    ids = [m["frame_id"] for m in res[0]["per_keyframe"]]
    assert len(ids) == res[0]["keyframes"]
    split = split_by_keyframes(res, {"first": ids[:2], "rest": ids[2:], "none": []})
    for r, parts in zip(res, split):
        first = [m for m in r["per_keyframe"] if m["frame_id"] in ids[:2]]
        assert parts["first"]["frames"] == len(first) and parts["none"] == {"frames": 0}
        n1, n2 = parts["first"]["frames"], parts["rest"]["frames"]
        assert n1 + n2 == r["mean"]["frames"] - len([m for m in r["per_keyframe"] if m["frame_id"] not in ids])
    assert split[0]["first"]["frames"] * split[0]["first"]["abs_rel"] + split[0]["rest"]["frames"] * \
        split[0]["rest"]["abs_rel"] == pytest.approx(res[0]["mean"]["frames"] * res[0]["mean"]["abs_rel"])
    assert "first Abs Rel" in format_split_table(split)
    with pytest.raises(ValueError, match="incremental before"):
        evaluate_modes(room, model, ["revisit"])


def test_eval_model_hint_band_withholds_hints_at_depth_edges(room, model):
    """`eval model --hint-band N` renders the hints as `run --hint-band N`: fewer hinted pixels
    in the hint modes, and the no-hint mode is not touched."""
    from edge_app.model_eval import evaluate_modes
    modes = ["no-hint", "incremental", "revisit"]
    plain, band = (evaluate_modes(room, model, modes, frames=30, hint_band_px=b) for b in (0, 2))
    assert plain[0]["mean"] == band[0]["mean"] and band[0]["hint_coverage"] == 0
    assert band[2]["hint_coverage"] < plain[2]["hint_coverage"] and band[1]["hint_coverage"] < plain[1]["hint_coverage"]


def test_hint_min_confidence_sets_which_map_weights_give_incremental_hints(room, model, tmp_path):
    """`--hint-min-confidence`: a lower threshold than DESIGN.md's 0.025 gives more pixels an
    incremental hint (the map is the same until the hints differ), 0.025 itself is the default;
    the no-hint mode is not touched; a weight outside [0, 1] is refused by the pipeline and the CLI."""
    from edge_app.model_eval import evaluate_modes
    modes = ["no-hint", "incremental"]
    plain, given, low = (evaluate_modes(room, model, modes, frames=30, **kw)
                         for kw in ({}, {"hint_min_confidence": 0.025}, {"hint_min_confidence": 0.0}))
    assert plain[1]["mean"] == given[1]["mean"] and plain[1]["hint_coverage"] == given[1]["hint_coverage"]
    assert low[0]["mean"] == plain[0]["mean"] and low[0]["hint_coverage"] == 0
    assert low[1]["hint_coverage"] > plain[1]["hint_coverage"] > 0
    assert low[1]["mean"] != plain[1]["mean"]
    with pytest.raises(ValueError, match="hint_min_confidence"):
        DepthPipeline(model, "incremental", hint_min_confidence=1.5)
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "eval", "model", "--dataset", str(room.path),
                        "--hint-min-confidence", "-0.1", "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "a map weight in [0, 1]" in r.stderr
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "eval", "model", "--dataset", str(room.path),
                        "--hint-min-confidence", "0.01", "--record", "x", "-q"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0 and "--hint-min-confidence out" in r.stderr


def test_bench_pipeline_times_every_stage_of_both_precisions(room, tmp_path):
    """`bench pipeline`: per-stage medians for edge int8 and fp32, for int8 with the landmarks
    in line after the depth (the baseline of making them in the background) and for int8 with
    onnxruntime's threads spinning, from the same run, the ratios, and the machine it ran on,
    printed and in the JSON."""
    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "bench", "pipeline", "--dataset", str(room.path),
                        "--repeats", "1", "-q", "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "per keyframe" in r.stdout and "int8 / fp32" in r.stdout and "machine: " in r.stdout
    assert "not spinning / spinning" in r.stdout
    res = json.loads(out.read_text())
    v = res["variants"]
    assert set(v) == {"edge-int8", "edge-fp32", "edge-int8-lm-after", "edge-int8-spinning"}
    assert res["machine"]["cores"] >= 1
    assert res["int8_over_int8_spinning"] == pytest.approx(
        v["edge-int8"]["per_keyframe_ms"] / v["edge-int8-spinning"]["per_keyframe_ms"], abs=1e-3)
    assert v["edge-int8"]["keyframes"] == v["edge-int8-spinning"]["keyframes"]
    assert res["landmarks_background_over_inline"] == pytest.approx(
        v["edge-int8"]["per_keyframe_ms"] / v["edge-int8-lm-after"]["per_keyframe_ms"], abs=1e-3)
    assert v["edge-int8"]["keyframes"] == v["edge-int8-lm-after"]["keyframes"]
    for name in v:
        assert v[name]["keyframes"] >= 3
        assert all(v[name]["stages_ms"][s] > 0 for s in ("encoder", "hint_render", "predict", "fusion", "landmarks"))
        assert v[name]["per_keyframe_p95_ms"] >= v[name]["per_keyframe_ms"] > v[name]["stages_ms"]["predict"]
    assert res["int8_over_fp32"] == pytest.approx(v["edge-int8"]["per_keyframe_ms"] / v["edge-fp32"]["per_keyframe_ms"],
                                                  abs=1e-3)


def test_bench_pipeline_realtime_hands_frames_over_at_their_own_rate(room):
    """`--realtime`: every run takes at least the sequence's own duration (40 frames at 10 fps),
    each variant reports the frames' largest lag, and the table says how frames were fed."""
    import time
    from edge_app.bench import bench_pipeline, format_bench_pipeline
    span_s = room.read(len(room) - 1).timestamp_s - room.read(0).timestamp_s
    t0 = time.perf_counter()
    res = bench_pipeline(room, DEFAULT_MODEL_DIR, repeats=1, progress=False, landmarks=False, realtime=True)
    assert time.perf_counter() - t0 >= len(res["variants"]) * span_s > 0
    assert res["realtime"] and all(np.isfinite(v["max_frame_lag_ms"]) for v in res["variants"].values())
    text = format_bench_pipeline(res)
    assert "at their own rate" in text and "largest frame lag" in text


def test_realtime_feed_reports_how_late_a_pipeline_that_cannot_keep_up_is(room, model):
    """The lag that `--realtime` reports: with every frame stamped at the same instant, a frame
    is due at once, so its lag is the time spent on the frames before it. Lags then rise from 0
    at the first frame, and the last one's is at least the wall time of the keyframes before it."""
    import dataclasses
    from tqdm import tqdm
    from edge_app.bench import _feed
    frames = [dataclasses.replace(f, timestamp_s=0.0) for f in _frames(room)]
    frames.append(dataclasses.replace(frames[-1], frame_id=frames[-1].frame_id + 1))   # same pose: no keyframe
    pipe = DepthPipeline(model, "incremental")
    with tqdm(total=len(frames), disable=True) as bar:
        lags_s = _feed(pipe, frames, True, bar)
    assert len(lags_s) == len(frames) and lags_s[0] < 0.01
    assert all(b > a for a, b in zip(lags_s, lags_s[1:]))
    kf_ms = pipe.stats.keyframe_total_ms
    assert pipe.stats.frames == len(frames) and len(kf_ms) >= 3 and lags_s[-1] >= sum(kf_ms) / 1000


def test_run_feeds_the_serial_link_with_each_keyframe(room, model, tmp_path):
    """run_session -> ObstacleSender over a real pty -> FakeRobot: the last decoded message holds
    the obstacle distances of the last predicted keyframe's depth."""
    import os
    import time
    from edge_app.serial_link import ObstacleSender, obstacle_distances
    from sim.fake_robot import FakeRobot
    master, slave = os.openpty()
    kfs = []
    try:
        with FakeRobot(master) as robot, ObstacleSender(os.ttyname(slave)) as tx:
            robot.start()

            def on_kf(kf):
                kfs.append(kf)
                tx.update(kf.depth_hw, kf.K_33)
            run_session(_frames(room)[:20], model, "incremental", None, tmp_path / "o", MapStore(tmp_path / "m"),
                        on_keyframe=on_kf)
            time.sleep(0.35)                        # at least two 10 Hz re-sends of the last one
            last = robot.last_obstacle()
        assert kfs and last is not None
        assert list(last.distances) == obstacle_distances(kfs[-1].depth_hw, kfs[-1].K_33)["distances"]
    finally:
        os.close(slave)


def test_eval_revisit_compares_moved_poses_with_aligned_ones(room, tmp_path):
    """`eval revisit`: a first visit, the aligned revisit and one revisit with moved poses
    (relocalising first) all run, are scored, and leave the first visit's map as it was."""
    from edge_app.eval_revisit import evaluate_revisits, format_revisits
    model = DepthModel(precision="int8")
    res = evaluate_revisits(room, model, split=20, trials=1, log=lambda *a: None, out_dir=tmp_path)
    row = res["trial_rows"][0]
    assert res["aligned"]["keyframes"] >= 3 and 0 < res["aligned"]["abs_rel"] < 5
    assert row["keyframes"] >= 3 and 0 < row["abs_rel"] < 5
    # a refused session never touches the stored map; an accepted one reports its error
    assert row["map_saved"] == row["accepted"]
    assert ("error_cm" in row) == row["accepted"]
    assert res["summary"]["trials"] == 1 and "aligned poses" in format_revisits(res)
    with pytest.raises(ValueError, match="split"):
        evaluate_revisits(room, model, split=0, trials=1)


def test_record_in_manifest_keeps_the_files_valid_and_compares_the_precisions(tmp_path):
    """`eval model --record`: the table goes into the manifest with the machine it was measured
    on; with both precisions recorded, the int8 change of Abs Rel per mode; the model still loads."""
    import shutil
    from edge_app.model_eval import record_in_manifest
    d = tmp_path / "edge"
    shutil.copytree(DEFAULT_MODEL_DIR, d)
    row = lambda mode, a: {"mode": mode, "mean": {"abs_rel": a, "frames": 3}, "per_keyframe_ms": 80.0,  # noqa: E731
                           "hint_coverage": 0.5}
    record_in_manifest(d, "room", "fp32", [row("no-hint", 0.10), row("revisit", 0.08)], "a room")
    record_in_manifest(d, "room", "int8", [row("no-hint", 0.11), row("revisit", 0.08)], "a room")
    m = json.loads((d / "manifest.json").read_text())["metrics"]
    assert m["room_int8"]["no-hint"]["abs_rel"] == 0.11 and m["room_int8"]["machine"]["cores"] >= 1
    assert m["room_int8_vs_fp32_abs_rel_change_pct"] == {"no-hint": 10.0, "revisit": 0.0}
    DepthModel(d, "int8")                                   # the sha256 entries still match
    with pytest.raises(ValueError, match="metrics name"):
        record_in_manifest(d, "../x", "int8", [], "a room")


def test_landmarks_made_in_the_background_are_the_landmarks_made_in_line(room, model):
    """The landmark stage in its background thread builds exactly what it builds in line, and
    the depths do not change, also when the caller overwrites a frame's image once `process`
    has returned (as a source reusing its buffers would); its errors still reach the caller."""
    import dataclasses
    import threading
    from edge_app.visual_reloc import LandmarkBuilder

    class Recording(LandmarkBuilder):
        def add_keyframe(self, *a):
            self.threads.append(threading.current_thread().name)
            return super().add_keyframe(*a)
    frames = _frames(room)[:24]
    out = {}
    for alongside in (True, False):
        lm = Recording()
        lm.threads = []
        pipe = DepthPipeline(model, "incremental", landmarks=lm, landmarks_alongside=alongside)
        kfs = []
        for f in frames:
            f = dataclasses.replace(f, rgb_hw3=f.rgb_hw3.copy())
            kfs.append(pipe.process(f))
            f.rgb_hw3[:] = 0                            # the source's buffer, reused
        kfs = [k for k in kfs if k is not None]
        pipe.finish()
        out[alongside] = (kfs, pipe.landmarks.landmarks, pipe.stats.summary())
        main = threading.main_thread().name
        assert lm.threads and all((t != main) == alongside for t in lm.threads), lm.threads
    (a, la, sa), (b, lb, _) = out[True], out[False]
    assert len(a) == len(b) >= 3 and all(np.array_equal(x.depth_hw, y.depth_hw) for x, y in zip(a, b))
    assert len(la.points_n3) > 0 and np.array_equal(la.points_n3, lb.points_n3)
    assert np.array_equal(la.desc_n32, lb.desc_n32)
    assert sa["stages_ms"]["landmarks"]["median"] > 0 and sa["per_keyframe_ms"]["median"] > 0

    class Broken(LandmarkBuilder):
        def add_keyframe(self, *a):
            raise RuntimeError("feature extractor failed")
    pipe = DepthPipeline(model, "incremental", landmarks=Broken())
    with pytest.raises(RuntimeError, match="feature extractor failed"):
        for f in frames:
            pipe.process(f)
