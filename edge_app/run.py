"""`edge-app run`: one capture session through the pipeline, with its outputs.

Writes into the output folder: `depth/<frame_id>.png` (uint16 mm at the model's output size)
for every predicted keyframe with `depth/intrinsics.json` (the K each belongs to), `mesh.ply`
(coloured by confidence), `timings.json` (per stage median / p95, per keyframe), and, where the
source has ground truth, `metrics.json` (the keys of `eval depth`, scored at the ground truth's
resolution). The location's map is saved at the end and every `save_every_s` seconds.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import numpy as np

from .alloc import release_memory
from .depth_io import write_depth_png
from .depth_model import DepthModel
from .map_file import utc_now
from .map_store import MapStore
from .map_scale import MapScaleConfig
from .pipeline import MODES, STAGES, DepthPipeline, run_offline
from .tsdf_map import TsdfMap


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    tmp.replace(path)


class _Outputs:
    """Depth PNGs and their intrinsics, written as keyframes arrive."""

    def __init__(self, out_dir: Path):
        self.dir = Path(out_dir)
        self.depth_dir = self.dir / "depth"
        self.depth_dir.mkdir(parents=True, exist_ok=True)
        for old in self.depth_dir.glob("*.png"):
            old.unlink()
        self.K: dict[str, list] = {}
        self.size_wh = None

    def add(self, kf) -> None:
        write_depth_png(self.depth_dir / f"{kf.frame_id}.png", kf.depth_hw)
        self.K[str(kf.frame_id)] = np.asarray(kf.K_33).tolist()
        self.size_wh = (kf.depth_hw.shape[1], kf.depth_hw.shape[0])

    def close(self) -> None:
        info: dict = {"frames": self.K}
        if self.size_wh:
            info["width"], info["height"] = self.size_wh
            ks = list(self.K.values())
            if all(np.allclose(k, ks[0]) for k in ks):
                info["K"] = ks[0]
        _write_json(self.depth_dir / "intrinsics.json", info)


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc (Linux); NaN elsewhere."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        import os
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return float("nan")


def timing_table(summary: dict) -> str:
    rows = summary.get("stages_ms", {})
    lines = [f"{'stage':14s} {'median ms':>10s} {'p95 ms':>8s} {'max ms':>8s} {'n':>6s}", "-" * 50]

    def row(name, r):
        return f"{name:14s} {r['median']:10.2f} {r['p95']:8.2f} {r['max']:8.2f} {r['n']:6d}"
    lines += [row(k, rows[k]) for k in STAGES if k in rows]
    if "per_keyframe_ms" in summary:
        lines.append(row("per keyframe", summary["per_keyframe_ms"]))
    return "\n".join(lines)


def run_session(frames, model: DepthModel, mode: str, location: str, out_dir, store: MapStore,
                ground_truth=None, save_every_s: float = 30.0, progress=None, log=print,
                hint_band_px: int = 0, on_keyframe=None, relocalise: bool = True, marker=None,
                landmarks: bool = True, align_in_line: bool = False, revise_in_line: bool = False,
                refine_poses: Optional[str] = None, map_scale: bool = False,
                hint_min_confidence: Optional[float] = None) -> dict:
    """Run `frames` (an iterable of Frame; `len()` used for progress when it has one) through
    the pipeline in `mode`, write the outputs into `out_dir` and save the map as `location`
    (None: the map is not stored; revisit needs a location).
    Revisit with `relocalise` (the default): the session is aligned to the stored map first
    (`edge_app.relocalise`); the map is saved only once an alignment was accepted, with the
    alignment recorded in its header; without, the session is taken to share the map's world
    frame (e.g. a replay of the sequence that built it).
    `marker` (an `edge_app.marker.MarkerConfig`): look for that ArUco marker in every frame
    (streaming modes); a consensus pose is recorded in the map header on save, and a revisit
    whose stored map has one is aligned by it as soon as the session sees it (geometry is
    still tried meanwhile).
    `landmarks` (streaming modes with a location): triangulate the keyframes' image features
    into landmarks stored next to the map (`edge_app.visual_reloc`); a revisit is then
    relocalised from them as well as from geometry, whichever accepts first.
    `align_in_line`: run the geometric alignment attempts, and the landmarks with the visual
    aligner's attempts on them, in the pipeline's thread, so that each lands at the keyframe that
    started it (reproducible replays; a live session stalls while an attempt runs, 13-15 s each
    in the 7-Scenes revisit, 0.3-0.45 s for a visual check against the stored map). Default: in
    background threads, taking effect when done (the visual ones start after each keyframe's
    depth and land at the first frame after they end).
    `revise_in_line`: once a revisit is aligned, predict all the keyframes kept from before it
    again in the keyframe that brought the acceptance (0.6-1.1 s there in the 7-Scenes revisit).
    Default: one in each following frame that is not a keyframe.
    `refine_poses` ("pnp" or "epipolar", None = off): check each source's pose relative to the
    keyframe against the images and refine it that way where they disagree
    (`edge_app.source_poses`; stage "source_poses").
    `map_scale`: multiply each hinted prediction by its median ratio to the hint before it is
    written or fused (`edge_app.map_scale`, not in the paper; stage "map_scale").
    `hint_min_confidence`: incremental mode renders no hint where the map's weight is below it
    (None: DESIGN.md §3's 0.025, `pipeline.HINT_MIN_CONFIDENCE`; README "A hint that repeats the
    prediction").
    `ground_truth`: a SequenceReader with depth to score against (None: no metrics.json).
    `on_keyframe(kf)`: called with every predicted keyframe as it comes (e.g. the serial link).
    Returns the summary written to timings.json (plus "metrics" and "per_frame_metrics" when scored)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    outputs = _Outputs(out)
    meta = {"model_id": model.model_id, "mode": mode}
    save_ms: list[float] = []
    decode_ms: list[float] = []
    rss: list[tuple[int, float, int]] = []      # (frames seen, RSS MB, map blocks), every 100 frames

    def save(tsdf: TsdfMap) -> dict:
        if location is None or not _may_save(pipe):
            return {}
        t0 = time.perf_counter()
        info = store.save(location, tsdf, meta)
        if builder is not None and landmarks_ok:
            from .visual_reloc import Landmarks, VisualConfig
            pipe.wait_landmarks()               # the last keyframe's may still be being made
            new = builder.landmarks.transformed(pipe.map_T_session)
            keep = stored_lm if (mode == "revisit" and stored_lm is not None) else Landmarks()
            info["landmarks"] = len(new) + len(keep)
            info["landmarks_bytes"] = store.save_landmarks(location, keep.merged(new, VisualConfig().max_landmarks))
        # the encoder's copies of the map (tens of MB) are freed now; with the CLI's allocator
        # settings RSS would keep them (measured: +63 MB after the first periodic save)
        release_memory()
        save_ms.append((time.perf_counter() - t0) * 1000)
        return info

    def timed(it):
        """Yield from `it`, timing each step (decoding and the source's own work)."""
        it = iter(it)
        while True:
            t0 = time.perf_counter()
            try:
                f = next(it)
            except StopIteration:
                return
            decode_ms.append((time.perf_counter() - t0) * 1000)
            yield f

    builder = stored_lm = None
    landmarks_ok = True       # False: the stored landmarks file is damaged; it is left as it is
    if landmarks and mode != "offline" and location is not None:
        from .visual_reloc import LandmarkBuilder
        builder = LandmarkBuilder()
    refiner = None
    if refine_poses:
        from .source_poses import SourcePoseConfig, SourcePoseRefiner
        refiner = SourcePoseRefiner(SourcePoseConfig(method=refine_poses))
    scaler = MapScaleConfig() if map_scale else None
    t_start = time.perf_counter()
    src = timed(frames)
    if progress is not None:
        src = progress(src, total=len(frames) if hasattr(frames, "__len__") else None, desc=mode)
    if mode == "offline":
        kfs, p1, pipe = run_offline(src, model, on_pass=lambda s: log(f"offline: {s}"), hint_band_px=hint_band_px,
                                   pose_refiner=refiner, map_scale=scaler)
        for kf in kfs:
            outputs.add(kf)
            if on_keyframe is not None:
                on_keyframe(kf)
        extra = {"pass1": p1.stats.summary()}
    else:
        tsdf = aligner = anchor = reloc = None
        stored_markers: dict = {}
        if marker is not None:
            from .marker import MarkerAnchor
            anchor = MarkerAnchor(marker)
        if mode == "revisit":
            if location is None or not store.exists(location):
                raise ValueError(f"location {location!r} has no stored map in {store.root}: revisit needs one "
                                 "(build it with --mode incremental first)")
            tsdf, header = store.load(location)
            from .marker import MARKER_META_KEY
            stored_markers = dict((header.get("extra") or {}).get(MARKER_META_KEY) or {})
            if builder is not None:
                from .visual_reloc import LandmarkError
                try:
                    stored_lm = store.load_landmarks(location)
                except LandmarkError as e:
                    landmarks_ok = False
                    log(f"revisit: {e}: not used, not replaced (visual relocalisation off for this session)")
            if relocalise:
                from .relocalise import Relocaliser, RevisitAligner
                from .visual_reloc import FirstAccepted, VisualAligner
                t0 = time.perf_counter()
                reloc = Relocaliser(tsdf)
                # its check runs where its attempts do (the pipeline's landmark worker by default)
                visual = (VisualAligner(stored_lm, stored_map=tsdf)
                          if stored_lm is not None and len(stored_lm) else None)
                aligner = FirstAccepted(visual, RevisitAligner(reloc, background=not align_in_line))
                log(f"revisit: relocalising against {location!r} ({tsdf.num_blocks} blocks, "
                    f"{len(stored_lm) if visual else 'no'} landmarks; map features in "
                    f"{time.perf_counter() - t0:.1f} s); no hints until an alignment is accepted")
        pipe = DepthPipeline(model, mode, tsdf=tsdf, hint_band_px=hint_band_px, aligner=aligner, marker=anchor,
                             stored_markers=stored_markers if relocalise else None, landmarks=builder,
                             landmarks_alongside=not align_in_line, revise_in_line=revise_in_line,
                             pose_refiner=refiner, map_scale=scaler, hint_min_confidence=hint_min_confidence)
        reloc_wall_s = None

        def drain(at_end: bool = False) -> None:
            """Write the keyframes predicted again once the revisit was aligned (at the end: by
            an attempt that ended with the session), and log the alignment once; a relocalisation
            that failed at the end is reported below instead."""
            nonlocal reloc_wall_s
            for r in pipe.revised:
                outputs.add(r)
            pipe.revised.clear()
            if (aligner is not None and reloc_wall_s is None and pipe.map_T_session is not None
                    and not (at_end and pipe.relocalisation_failed)):
                reloc_wall_s = time.perf_counter() - t_start
                log(_reloc_line(pipe, reloc_wall_s))
                if reloc is not None:
                    reloc.close()       # its RANSAC process: no attempt is needed any more

        t_save = time.perf_counter()
        extra = {}
        try:
            for n, f in enumerate(src):
                if n % 100 == 0:
                    rss.append((n, round(rss_mb(), 1), pipe.tsdf.num_blocks))
                kf = pipe.process(f)
                drain()
                if kf is None:
                    continue
                outputs.add(kf)
                if on_keyframe is not None:
                    on_keyframe(kf)
                if progress is not None and hasattr(src, "set_postfix"):
                    el = time.perf_counter() - t_start
                    src.set_postfix(keyframes=pipe.stats.predicted, kf_per_s=f"{pipe.stats.predicted / el:.2f}")
                if time.perf_counter() - t_save > save_every_s:
                    save(pipe.tsdf)
                    t_save = time.perf_counter()
        except KeyboardInterrupt:
            # stopping a live session is normal: keep what was fused (saved below)
            log(f"interrupted after {pipe.stats.frames} frames: saving the map and outputs")
            extra["interrupted"] = True
        if extra.get("interrupted") and aligner is not None and aligner.in_flight:
            _finish_cancellable(pipe, aligner, log)
        else:
            pipe.finish()
        drain(at_end=True)
        if reloc is not None:
            reloc.close()
        if aligner is not None:
            extra["relocalisation"] = _reloc_summary(pipe, aligner, reloc_wall_s)
            if pipe.relocalisation_failed:
                log(f"revisit: no alignment to {location!r} was accepted "
                    f"({len(aligner.attempts)} attempts; last: {aligner.attempts[-1].reason if aligner.attempts else 'none'}); "
                    "the stored map is left as it was, the session's own map is in the outputs")
            else:
                from .relocalise import ALIGNMENT_META_KEY, alignment_record
                if pipe.aligned_by == "marker":
                    a = pipe.marker_alignment
                    rec = {"session_id": store.session_id, "map_T_session": pipe.map_T_session.tolist(),
                           "accepted": True, "keyframes": pipe.aligned_at_keyframe, "marker_id": a["marker_id"],
                           "observations": a["observations"], "spread_m": a["spread_m"],
                           "spread_deg": a["spread_deg"], "time_utc": utc_now()}
                else:
                    rec = alignment_record(aligner.accepted, store.session_id)
                meta[ALIGNMENT_META_KEY] = {store.session_id: {**rec, "method": pipe.aligned_by}}
        if anchor is not None and pipe.map_T_session is not None and not pipe.relocalisation_failed:
            from .marker import MARKER_META_KEY
            new = {k: v for k, v in anchor.records(pipe.map_T_session).items() if k not in stored_markers}
            if new:
                meta[MARKER_META_KEY] = new
                log(f"markers recorded in the map: {', '.join(sorted(new))}")
    outputs.close()
    tsdf = pipe.tsdf
    rss.append((pipe.stats.frames, round(rss_mb(), 1), tsdf.num_blocks))   # before the final save and mesh
    if tsdf.num_blocks == 0:
        raise ValueError(f"no keyframe was predicted from {pipe.stats.frames} frames "
                         f"({pipe.stats.no_pose} without a valid pose): nothing to save")
    saved = save(tsdf)
    mesh = tsdf.extract_mesh(colour_by_confidence=True)
    import open3d as o3d
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
    pipe.stats.timings_ms["decode"] = decode_ms
    pipe.stats.timings_ms["save"] = save_ms
    summary = {**pipe.stats.summary(), **extra, "mode": mode, "model": model.model_id, "location": location,
               "map": saved, "wall_s": round(time.perf_counter() - t_start, 2),
               "rss_mb_blocks": rss, "rss_mb_after_save_and_mesh": round(rss_mb(), 1),
               "tsdf_blocks": tsdf.num_blocks, "hint_min_confidence": pipe.hint_min_confidence,
               "mesh": str(out / "mesh.ply"), "mesh_triangles": len(mesh.triangles)}
    if ground_truth is not None:
        from .evaluate import depth_result_to_json, evaluate_depth
        res = evaluate_depth(ground_truth, outputs.depth_dir, progress=False)
        metrics = depth_result_to_json(res)
        _write_json(out / "metrics.json", metrics)
        summary["metrics"] = res["mean"]
        summary["per_frame_metrics"] = metrics["per_frame"]
    _write_json(out / "timings.json", {k: v for k, v in summary.items() if k not in ("metrics", "per_frame_metrics")})
    return summary


def _may_save(pipe: DepthPipeline) -> bool:
    """A revisit's map is saved only once the session is aligned to it."""
    return pipe.map_T_session is not None and not pipe.relocalisation_failed


def _reloc_line(pipe: DepthPipeline, wall_s: float) -> str:
    if pipe.relocalisation_failed:
        return f"revisit: gave up relocalising after {pipe.aligner.keyframes_seen} keyframes ({wall_s:.1f} s)"
    if pipe.aligned_by == "marker":
        m = pipe.marker_alignment
        return (f"revisit: aligned by marker {m['marker_id']} ({m['observations']} views, spread "
                f"{m['spread_m'] * 100:.1f} cm / {m['spread_deg']:.1f} deg) after {wall_s:.1f} s; hints from now on")
    a = pipe.aligner.accepted
    if pipe.aligned_by == "visual":
        how = f"landmarks: {a.inliers} inliers in {a.agreeing_frames} keyframes, RMSE {a.reproj_rmse_px:.2f} px"
    else:
        how = f"geometry: fitness {a.fitness:.2f}, rmse {a.rmse_m * 100:.2f} cm, agree {a.visible_agree:.2f}"
    return (f"revisit: aligned to the stored map at keyframe {pipe.aligned_at_keyframe} after {wall_s:.1f} s "
            f"({how}); hints from now on")


def _reloc_reason(pipe: DepthPipeline, aligner) -> str:
    """Why the revisit was aligned, or why the last attempt was refused. Not simply the last
    attempt's reason: after one aligner accepts, another's cancelled attempt may end later."""
    if pipe.aligned_by == "marker":
        return f"aligned by marker {pipe.marker_alignment['marker_id']}"
    if pipe.aligned_by is not None:
        return aligner.accepted.reason
    return aligner.attempts[-1].reason if aligner.attempts else "no attempt (too few keyframes)"


def _finish_cancellable(pipe: DepthPipeline, aligner, log) -> None:
    """`pipe.finish()` after a Ctrl-C while an alignment attempt runs (it can take seconds, and
    an alignment it accepts still saves the session into the stored map): a second Ctrl-C
    drops the attempt instead of interrupting the save."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():    # signals reach only the main thread
        pipe.finish()
        return

    def drop(signum, frame):
        log("interrupted again: the alignment attempt in flight is dropped")
        aligner.cancel()
    prev = signal.signal(signal.SIGINT, drop)
    try:
        log("revisit: waiting for the alignment attempt in flight (Ctrl-C again to drop it)")
        pipe.finish()
    finally:
        signal.signal(signal.SIGINT, prev)


def _reloc_summary(pipe: DepthPipeline, aligner, wall_s) -> dict:
    """What timings.json records of a revisit's relocalisation."""
    ok = pipe.aligned_by is not None
    return {"accepted": ok, "method": pipe.aligned_by, "keyframes_to_accept": pipe.aligned_at_keyframe,
            "repredicted_keyframes": pipe.repredicted,
            "wall_s_to_accept": None if not ok else round(wall_s, 2),
            "compute_s": round(aligner.time_s, 2), "attempts": len(aligner.attempts),
            "map_T_session": None if not ok else np.asarray(pipe.map_T_session).tolist(),
            "last_reason": _reloc_reason(pipe, aligner),
            "gave_up": bool(aligner.gave_up),
            "attempt_log": [a.to_dict() for a in aligner.attempts]}


def default_sim_dir(seed: int) -> Path:
    import os
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "edge-app" / "scenes"
    return base / f"seed{seed}"


def open_source(spec: str, faults: str = "", seed: int = 0, frames: Optional[int] = None):
    """A frame source from `replay:PATH`, `sim:SEED` or `oak`; returns (source, ground-truth
    sequence or None)."""
    from sim.camera import FaultConfig, SimulatedCamera
    from .datasets import open_sequence
    kind, _, arg = spec.partition(":")
    if kind == "replay" and arg:
        seq = open_sequence(arg)
    elif kind == "sim" and arg:
        try:
            sim_seed = int(arg)
        except ValueError:
            raise ValueError(f"--source sim:SEED needs an integer seed, got {arg!r}") from None
        from .datasets import OwnSequence
        from sim.scene import generate_scene
        d = default_sim_dir(sim_seed)
        n = frames or 300
        if not ((d / "scene.json").is_file() and len(OwnSequence(d)) >= n):
            generate_scene(d, seed=sim_seed, frames=n, overwrite=True)
        seq = OwnSequence(d)
    elif kind == "oak":
        from .oak_source import OakSource
        return OakSource(), None
    else:
        raise ValueError(f"--source must be replay:PATH, sim:SEED or oak, got {spec!r}")
    cam = SimulatedCamera(seq, rate="fast", faults=FaultConfig.parse(faults), seed=seed, stop=frames)
    has_gt = len(seq) > 0 and seq.read(0).depth_hw is not None
    return cam, (seq if has_gt else None)
