"""Relocalisation against a stored map (edge_app.relocalise, issue 6).

Real data: the stored map is the 7-Scenes kitchen fused from frames 0-99 (every 2nd frame here
to keep the file fast; the benchmark fuses all 100), the session is frames 100-199 with every
pose premultiplied by an unknown rigid transform (up to 180 deg about gravity, a tilt up to
30 deg about any axis, up to 3 m). Synthetic rooms give the wrong-room and revisit cases.
The full 10-trial figures come from `edge_app.bench_reloc.bench_relocalisation`; this file runs
10 seeded trials on 7-Scenes and a few of the slower cases (deterministic, so a pass here is
a pass every time).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from edge_app.bench_reloc import (build_map, gravity_up, keyframe_indices, load_views, random_session_T,
                                  replay)
from edge_app.datasets import open_sequence
from edge_app.geometry import invert_T, rotation_about
from edge_app.map_store import MapStore
from edge_app.relocalise import (ALIGNMENT_META_KEY, RelocConfig, Relocaliser, alignment_error,
                                 alignment_record, merged_alignment_meta, session_cloud)

K_SESSION = 3       # keyframes in the session cloud (bench: 10/10 on 7-Scenes from K = 1)
TRIALS = 10         # seeded 7-Scenes trials (~1 s each); fewer for the slower wrong-room cases
MAX_T_M, MAX_R_DEG = 0.05, 2.0


def _attempt(reloc, depths, Ks, poses, session_T_map, views=True):
    """One try_align on the session cloud of these views, poses moved by session_T_map."""
    sP = [session_T_map @ T for T in poses]
    pc = session_cloud(depths, Ks, sP)
    a = reloc.try_align(pc, views=list(zip(depths, Ks, sP)) if views else None)
    return a, alignment_error(a.map_T_session, invert_T(session_T_map), np.asarray(pc.points))


def _transforms(n: int, up, seed: int):
    return [random_session_T(np.random.default_rng(s), up) for s in np.random.SeedSequence(seed).spawn(n)]


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def kitchen(seven_scenes_path):
    """Stored map (frames 0-99) and the first K_SESSION session keyframes of frames 100-199."""
    seq = open_sequence(seven_scenes_path)
    md, mK, mP = load_views(seq, range(0, 100, 2))
    # keyframes of the session from the pose files alone (decoding 100 frames costs ~9 s)
    poses = [np.loadtxt(seven_scenes_path / f"frame-{i:06d}.pose.txt") for i in range(100, 200)]
    kf = keyframe_indices(poses)[:K_SESSION]
    sd, sK, sP = load_views(seq, [100 + i for i in kf])
    up = gravity_up(mP + poses)
    return {"reloc": Relocaliser(build_map(md, mK, mP)), "session": (sd, sK, sP), "up": up,
            "map_views": (md, mK, mP)}


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    """Synthetic room A (map: path 0; revisit: path 1) and a different room B."""
    from sim.scene import generate_scene
    root = tmp_path_factory.mktemp("reloc_rooms")
    out = {}
    for name, seed, frames, variant in [("a_map", 3, 60, 0), ("a_revisit", 3, 40, 1), ("b", 6, 30, 0)]:
        generate_scene(root / name, seed, frames, size_wh=(256, 192), fps=10, progress=False, path_variant=variant)
        seq = open_sequence(root / name)
        out[name] = load_views(seq, range(len(seq)))
    out["reloc_a"] = Relocaliser(build_map(*out["a_map"]))
    out["up"] = gravity_up(out["a_map"][2])
    return out


# ---------------------------------------------------------------- real data
def test_gravity_axis_of_7scenes_world(kitchen):
    """7-Scenes' world is the first camera's frame: up is about -y (tilted by the camera's
    pitch), not z; the random transforms rotate about this axis."""
    up = kitchen["up"]
    assert up[1] < -0.9 and abs(np.linalg.norm(up) - 1) < 1e-9


def test_kitchen_realigns_under_unknown_transform(kitchen):
    """K session keyframes under an unknown transform align to within 5 cm / 2 deg.
    (The errors, ~1.3 deg, are mostly the reference's own: ICP started at the ground-truth
    poses moves 1-1.5 deg, with better fitness, i.e. the 7-Scenes poses of frames 100+ are
    that inconsistent with frames 0-99.)"""
    ok = 0
    for T in _transforms(TRIALS, kitchen["up"], seed=0):
        a, (et, er) = _attempt(kitchen["reloc"], *kitchen["session"], T)
        ok += a.accepted and et <= MAX_T_M and er <= MAX_R_DEG
        assert a.accepted or not (et <= MAX_T_M and er <= MAX_R_DEG), a.reason
        assert a.time_s < 20
    assert ok >= 9, f"{ok}/{TRIALS} trials aligned"


def test_deterministic_and_cloud_only(kitchen):
    """Same input and seed -> the same transform (RANSAC runs seeded on one thread); without
    views the cloud-only rule (fitness >= 0.6) still accepts this overlap-rich session."""
    T = _transforms(1, kitchen["up"], seed=7)[0]
    sd, sK, sP = kitchen["session"]
    pc = session_cloud(sd, sK, [T @ P for P in sP])
    a1 = kitchen["reloc"].try_align(pc)
    a2 = kitchen["reloc"].try_align(session_cloud(sd, sK, [T @ P for P in sP]))
    np.testing.assert_allclose(a1.map_T_session, a2.map_T_session, atol=1e-9)
    assert a1.accepted and a1.visible_agree == -1.0, a1.reason
    et, er = alignment_error(a1.map_T_session, invert_T(T), np.asarray(pc.points))
    assert et <= MAX_T_M and er <= MAX_R_DEG


def test_ransac_in_the_worker_process_gives_the_results_of_ransac_in_the_thread(kitchen):
    """RANSAC runs in a child process by default (`edge_app.ransac_worker`): its transforms
    are exactly those of RANSAC in the calling thread, and so are the attempt's verdict and,
    up to the ICP's multi-threaded sums, its transform."""
    from edge_app.relocalise import _canonical, _features
    T = _transforms(1, kitchen["up"], seed=11)[0]
    proc = kitchen["reloc"]
    thread = Relocaliser(proc.tsdf_map, ransac_process=False)
    assert proc.ransac_worker is not None and proc.ransac_worker.alive and thread.ransac_worker is None
    sd, sK, sP = kitchen["session"]
    src_down, src_fpfh = _features(_canonical(session_cloud(sd, sK, [T @ P for P in sP])), proc.config)
    for seed in (0, 1):
        raw = [r._ransac(src_down, src_fpfh, 0.05, seed, None) for r in (proc, thread)]
        assert np.array_equal(*raw), raw
    a, _ = _attempt(proc, *kitchen["session"], T)
    b, _ = _attempt(thread, *kitchen["session"], T)
    assert a.accepted and b.accepted, (a.reason, b.reason)
    np.testing.assert_allclose(a.map_T_session, b.map_T_session, rtol=0, atol=1e-6)
    assert proc.ransac_fallback is None


def test_an_attempt_asked_to_stop_during_ransac_stops_its_process(kitchen):
    """`stop` is also asked while the child runs RANSAC: the child is killed there (not after
    its run) and the attempt refused; the next attempt starts a new child and finds what an
    uninterrupted one finds. A child that dies otherwise is reported (a RuntimeWarning
    naming it) and RANSAC falls back to the calling thread, with the same result."""
    T = _transforms(1, kitchen["up"], seed=12)[0]
    reloc = Relocaliser(kitchen["reloc"].tsdf_map)
    calls = []

    first = reloc.ransac_worker

    def stop():         # false until the child holds the map's features and has its RANSAC job, then
        if first._map_ready:        # true at the second poll (40 ms into a run of seconds)
            calls.append(1)
        return len(calls) > 1
    sd, sK, sP = kitchen["session"]
    pc = session_cloud(sd, sK, [T @ P for P in sP])
    a = reloc.try_align(pc, stop=stop)
    assert not a.accepted and a.reason.startswith("stopped") and a.fitness == 0.0
    # killed while its RANSAC ran: a run that had returned would have left the child alive
    assert first._map_ready
    assert not first.alive and first._proc.returncode is not None
    b = reloc.try_align(session_cloud(sd, sK, [T @ P for P in sP]))
    assert reloc.ransac_worker is not first and reloc.ransac_worker.alive and b.accepted, b.reason
    ref = kitchen["reloc"].try_align(session_cloud(sd, sK, [T @ P for P in sP]))
    np.testing.assert_allclose(b.map_T_session, ref.map_T_session, rtol=0, atol=1e-6)
    reloc.ransac_worker._proc.kill()
    reloc.ransac_worker._proc.wait()
    with pytest.warns(RuntimeWarning, match="RANSAC worker process died"):
        c = reloc.try_align(session_cloud(sd, sK, [T @ P for P in sP]))
    assert reloc.ransac_worker is None and "died" in reloc.ransac_fallback
    np.testing.assert_allclose(c.map_T_session, ref.map_T_session, rtol=0, atol=1e-6)


def test_not_enough_seen_is_refused_cheaply(kitchen):
    sd, sK, sP = kitchen["session"]
    d = sd[0].copy()
    d[:, 20:] = 0  # a sliver of one view
    a = kitchen["reloc"].try_align(session_cloud([d], sK[:1], sP[:1]))
    assert not a.accepted and "not enough seen" in a.reason and a.time_s < 1.0


def test_gravity_prior(kitchen):
    """With the prior (max tilt 5 deg about the known up axes) a yaw-only transform is
    accepted and a 20 deg tilt refused with the prior named as the reason."""
    up = tuple(kitchen["up"])
    cfg = dataclasses.replace(RelocConfig(), max_tilt_deg=5.0, up_session=up, up_map=up)
    reloc = Relocaliser(kitchen["reloc"].tsdf_map, cfg)
    yaw = np.eye(4)
    yaw[:3, :3] = rotation_about(kitchen["up"], np.radians(120))
    yaw[:3, 3] = [1.0, -0.5, 2.0]
    tilted = yaw.copy()
    tilted[:3, :3] = rotation_about([1, 0, 0], np.radians(20)) @ yaw[:3, :3]
    a, _ = _attempt(reloc, *kitchen["session"], yaw)
    b, _ = _attempt(reloc, *kitchen["session"], tilted)
    assert a.accepted, a.reason
    assert not b.accepted and "gravity prior" in b.reason


# ---------------------------------------------------------------- wrong room / revisit
def test_other_room_is_refused_against_kitchen(kitchen, rooms):
    sd, sK, sP = rooms["b"]
    kf = keyframe_indices(sP)[:K_SESSION]
    for T in _transforms(3, rooms["up"], seed=1):
        a, _ = _attempt(kitchen["reloc"], [sd[i] for i in kf], [sK[i] for i in kf], [sP[i] for i in kf], T)
        assert not a.accepted, (a.fitness, a.visible_agree, a.see_through)
        assert a.reason


def test_other_room_is_refused_against_other_synthetic_room(rooms):
    """The harder wrong room: two box rooms with walls, floor and furniture."""
    sd, sK, sP = rooms["b"]
    kf = keyframe_indices(sP)[:K_SESSION]
    for T in _transforms(2, rooms["up"], seed=2):
        a, _ = _attempt(rooms["reloc_a"], [sd[i] for i in kf], [sK[i] for i in kf], [sP[i] for i in kf], T)
        assert not a.accepted, (a.fitness, a.visible_agree, a.see_through)


def test_synthetic_revisit_aligns_and_is_confirmed(rooms):
    """A second path through room A aligns to room A's map through the RevisitAligner loop
    (first try at 3 keyframes; an accepted attempt is confirmed by an independent one 3
    keyframes later), to within 5 cm / 2 deg."""
    d, K, P = rooms["a_revisit"]
    T = _transforms(1, rooms["up"], seed=3)[0]
    out = replay(rooms["reloc_a"], d, K, P, T, keyframe_indices(P))
    assert out["accepted"], [a["reason"] for a in out["attempts"]]
    assert out["correct"], (out["t_err_m"], out["r_err_deg"])
    last = out["attempts"][-1]
    assert last["kind"] == "confirm" and "confirmed" in last["reason"]
    assert out["keyframes_to_accept"] >= 3 + 3


# ---------------------------------------------------------------- metadata
def test_alignment_records_accumulate_in_the_map_header(tmp_path, rooms):
    """Two sessions saved into one location: both session records (MapStore's own) and both
    alignment records (header extra[ALIGNMENT_META_KEY], passed again on every save because
    MapStore does not carry "extra" over) are in the newest header, in one world frame."""
    from edge_app.relocalise import Alignment
    d, K, P = rooms["a_map"]
    m = build_map(d[:2], K[:2], P[:2])
    store = MapStore(tmp_path / "maps")
    store.save("room", m, meta={"session_id": "s-first", "model_id": "gt-depth"})
    _, h1 = store.load("room")
    T = np.eye(4)
    T[:3, 3] = [0.5, 0, 0]
    rec = alignment_record(Alignment(True, "accepted", map_T_session=T, fitness=0.8, rmse_m=0.011,
                                     keyframes=3), "s-second")
    store.save("room", m, meta={"session_id": "s-second", **merged_alignment_meta(h1, rec)})
    _, h2 = store.load("room")
    rec3 = alignment_record(Alignment(False, "fitness 0.1 < 0.25"), "s-third")
    store.save("room", m, meta={"session_id": "s-third", **merged_alignment_meta(h2, rec3)})
    _, h3 = store.load("room")
    assert [s["id"] for s in h3["sessions"]] == ["s-first", "s-second", "s-third"]
    assert h3["world_frame_id"] == h1["world_frame_id"]
    recs = h3["extra"][ALIGNMENT_META_KEY]
    assert set(recs) == {"s-second", "s-third"}
    assert recs["s-second"]["accepted"] and np.allclose(recs["s-second"]["map_T_session"], T)
    assert recs["s-third"]["rmse_m"] is None and not recs["s-third"]["accepted"]
    assert recs["s-second"]["time_utc"].endswith("Z")


# ---------------------------------------------------------------- background attempts
def _feed_both(reloc, views, T, kf):
    """The same keyframes into an in-line and a background RevisitAligner; the background one
    is waited for after every keyframe, so each result takes effect one keyframe later."""
    from edge_app.relocalise import RevisitAligner
    d, K, P = views
    inline, bg = RevisitAligner(reloc), RevisitAligner(reloc, background=True)
    returned_in_flight = 0
    for i in kf:
        if not inline.done:
            inline.add_keyframe(d[i], K[i], T @ P[i])
        if not bg.done:
            bg.add_keyframe(d[i], K[i], T @ P[i])
            returned_in_flight += bg.in_flight   # add_keyframe came back before the attempt ended
            bg.wait()
        if inline.done and bg.done:
            break
    bg.finish()
    return inline, bg, returned_in_flight


def test_background_attempts_find_what_in_line_attempts_find(rooms):
    """RevisitAligner(background=True) on the synthetic revisit: every attempt and
    confirmation starts at the same keyframe on the same keyframes as in line and finds the
    same transform with the same verdict; it takes effect at the next keyframe (when it is
    done by then), while `add_keyframe` returns with the attempt still running."""
    d, K, P = rooms["a_revisit"]
    T = _transforms(1, rooms["up"], seed=3)[0]
    inline, bg, returned_in_flight = _feed_both(rooms["reloc_a"], (d, K, P), T, keyframe_indices(P))
    assert inline.accepted is not None and bg.accepted is not None
    assert [(a.kind, a.keyframes, a.accepted, a.reason) for a in bg.attempts] == \
        [(a.kind, a.keyframes, a.accepted, a.reason) for a in inline.attempts]
    for a, b in zip(inline.attempts, bg.attempts):
        assert np.allclose(a.map_T_session, b.map_T_session, rtol=0, atol=1e-6)   # ICP sums in another thread order
        assert a.ready_keyframes == a.keyframes and b.ready_keyframes == b.keyframes + 1
    assert returned_in_flight == len(bg.attempts) >= 2
    assert bg.accepted.keyframes == inline.accepted.keyframes


def test_background_attempt_that_ends_with_the_session_still_counts(rooms):
    """The session ends while a background attempt runs: `finish` waits for it and lets it
    take effect (here a refused one on room B's keyframes against room A's map)."""
    from edge_app.relocalise import RevisitAligner
    d, K, P = rooms["b"]
    cfg = rooms["reloc_a"].config
    bg = RevisitAligner(rooms["reloc_a"], background=True)
    for i in keyframe_indices(P)[:cfg.first_attempt_keyframes]:
        bg.add_keyframe(d[i], K[i], P[i])
    assert bg.in_flight and bg.attempts == []
    a = bg.finish()
    assert not bg.in_flight and bg.attempts == [a] and a.keyframes == cfg.first_attempt_keyframes
    assert not a.accepted and a.reason


def test_an_attempt_asked_to_stop_is_refused_before_registration(rooms):
    """`try_align(stop=...)`: asked before each RANSAC run; once true the attempt ends there,
    refused with the reason (what `cancel` uses once another aligner has accepted)."""
    d, K, P = rooms["a_revisit"]
    pc = session_cloud(d[:6], K[:6], P[:6])
    a = rooms["reloc_a"].try_align(pc, views=list(zip(d[:6], K[:6], P[:6])), stop=lambda: True)
    assert not a.accepted and a.reason.startswith("stopped")
    assert a.fitness == 0.0 and a.visible_agree == -1.0 and a.n_session_points == len(pc.points)  # nothing registered
    ok = rooms["reloc_a"].try_align(pc, views=list(zip(d[:6], K[:6], P[:6])), stop=lambda: False)
    assert not ok.reason.startswith("stopped") and ok.fitness > 0


def test_first_accepted_stops_the_other_aligners(rooms):
    """FirstAccepted: once one aligner accepts, the others are cancelled (done, fed nothing
    more, their work in flight ends at `finish`)."""
    from edge_app.relocalise import RevisitAligner
    from edge_app.visual_reloc import FirstAccepted
    d, K, P = rooms["a_revisit"]
    T = _transforms(1, rooms["up"], seed=3)[0]
    inline, bg = RevisitAligner(rooms["reloc_a"]), RevisitAligner(rooms["reloc_a"], background=True)
    both = FirstAccepted(inline, bg)
    for i in keyframe_indices(P):
        both.add_keyframe(d[i], K[i], T @ P[i])
        if both.done:
            break
    assert both.accepted is inline.accepted and both.accepted_by == "geometry"
    assert bg.done and bg.accepted is None
    n, seen = len(bg.attempts), bg.keyframes_seen
    both.add_keyframe(d[-1], K[-1], T @ P[-1])
    both.finish()
    assert not bg.in_flight and bg.accepted is None and bg.keyframes_seen == seen
    assert len(bg.attempts) - n <= 1 and all(a.keyframes <= seen for a in bg.attempts)  # only the one in flight
