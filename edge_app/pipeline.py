"""The pipeline: frames in, keyframes chosen, hints rendered, depth predicted, fused, results out.

source -> `KeyframeBuffer` -> [`SourcePoseRefiner`] -> `TsdfMap.render` (hint) -> `DepthModel` ->
[`scale_to_map`] -> `TsdfMap.integrate`. This is the only module that knows all of them. With a
`map_scale` config (`edge_app.map_scale`, off by default, not in the paper) a hinted prediction
is multiplied by its median ratio to the hint before it is used (the session's own map that gives
its hints takes it unscaled, other maps scaled: `DepthPipeline._to_fuse`). With a `pose_refiner`
(`edge_app.source_poses`), each source's pose relative to the keyframe is checked against the
images and, where they disagree, refined (PnP against the source's own predicted depth, or
epipolar) before the model sees it; the keyframes' own poses stay as given. Modes (DESIGN.md §3):
- `incremental`: the hint is rendered from the TSDF built so far in this run;
- `revisit`: the hint comes from a stored map; new predictions are fused into it with conflict
  decay, so where the scene changed they win. With an `aligner` (a `RevisitAligner` on the
  stored map: a new capture session has its own world frame) keyframes are first predicted
  without hints and kept aside while the aligner looks for `map_T_session`; once it accepts,
  the kept keyframes are predicted again with the stored map's hint and fused into it through
  the alignment, one per frame between keyframes (`revise_in_line`: all at once, in the
  keyframe that brought the acceptance), and hints start. Nothing is
  fused into the stored map before that; if the aligner gives up, the session's keyframes go
  into a fresh map of their own (`relocalisation_failed`). Without an aligner the session is
  taken to be in the map's world frame already and hints start at the first keyframe;
- `offline`: two passes (`run_offline`): pass 1 without hints builds a TSDF, pass 2 predicts
  every keyframe again with that TSDF as the hint and sources from past and future keyframes,
  reusing pass 1's prepared images and encoder features;
- `no-hint`: the plain multi-view baseline (predictions are still fused, for the mesh).

Poses `world_T_cam` (metres, OpenCV axes). Frames without a valid pose are skipped and counted;
30 of them in a row clear the keyframe buffer (tracking lost).
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Optional

import numpy as np

from .depth_model import DepthModel, Prepared
from .frame import Frame
from .keyframes import KeyframeBuffer, source_penalty
from .map_scale import MapScaleConfig, scale_to_map
from .tsdf_map import TsdfMap
from .visual_reloc import same_features
from .workers import worker

MODES = ("incremental", "revisit", "offline", "no-hint")
HINT_MIN_CONFIDENCE = 0.025     # incremental: weaker voxels give no hint (DESIGN.md §3); revisit and
                                # offline hint from a whole earlier pass, like the training's full-TSDF hints
REVISIT_CONFLICT_DECAY = 0.5    # revisit: stored weight x this where a new observation disagrees
STAGES = ("decode", "keyframe", "source_poses", "hint_render", "encoder", "predict", "map_scale", "fusion", "landmarks", "visual",
          "relocalise", "marker", "revise", "save")


@dataclass
class Keyframe:
    """One predicted keyframe: depth (float32 metres) at the model's output size with its K."""
    frame_id: int
    depth_hw: np.ndarray
    K_33: np.ndarray
    world_T_cam: np.ndarray
    hint_coverage: float          # fraction of output pixels that had a hint
    timings_ms: dict
    map_scale: Optional[float] = None   # the factor `scale_to_map` applied, None where it did not

    @property
    def model_depth_hw(self) -> np.ndarray:
        """The model's own prediction (metres), before `scale_to_map`."""
        return self.depth_hw if self.map_scale is None else self.depth_hw / np.float32(self.map_scale)


@dataclass
class PipelineStats:
    frames: int = 0
    no_pose: int = 0
    keyframes: int = 0
    predicted: int = 0
    no_sources: int = 0
    buffer_cleared: int = 0
    timings_ms: dict = field(default_factory=dict)     # stage -> list of ms
    keyframe_total_ms: list = field(default_factory=list)
    hint_coverage: list = field(default_factory=list)  # per predicted keyframe, 0..1
    source_poses: dict = field(default_factory=dict)   # `SourceCheck.status` -> sources (with a pose refiner)
    map_scales: list = field(default_factory=list)     # factors applied by `scale_to_map` (with map_scale)

    def add_time(self, stage: str, ms: float) -> None:
        self.timings_ms.setdefault(stage, []).append(ms)

    def summary(self) -> dict:
        def st(v):
            return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(np.max(v)),
                    "n": len(v)}
        out = {"frames": self.frames, "no_pose": self.no_pose, "keyframes": self.keyframes,
               "predicted": self.predicted, "no_sources": self.no_sources, "buffer_cleared": self.buffer_cleared,
               "stages_ms": {k: st(self.timings_ms[k]) for k in STAGES if self.timings_ms.get(k)}}
        if self.keyframe_total_ms:
            out["per_keyframe_ms"] = st(self.keyframe_total_ms)
        if self.hint_coverage:
            out["hint_coverage_mean"] = float(np.mean(self.hint_coverage))
        if self.source_poses:
            out["source_poses"] = dict(sorted(self.source_poses.items()))
        if self.map_scales:
            f = np.asarray(self.map_scales)
            out["map_scale"] = {"scaled": len(f), "median": float(np.median(f)), "min": float(f.min()),
                                "max": float(f.max())}
        return out


@dataclass
class _Source:
    """What the keyframe buffer keeps of a frame for use as a source: encoder features and,
    with a pose refiner, its ORB features and (once predicted) its depth with K."""
    feats_chw: np.ndarray
    features: object = None          # visual_reloc.FrameFeatures
    depth_hw: Optional[np.ndarray] = None
    K_33: Optional[np.ndarray] = None


@dataclass
class _KF:
    """What a keyframe keeps for later use as a source (and for offline pass 2)."""
    frame_id: int
    world_T_cam: np.ndarray
    prep: Prepared
    feats_chw: np.ndarray
    source: Optional[_Source] = None


class DepthPipeline:
    """Feed frames in order with `process`; returns a `Keyframe` for each predicted keyframe
    (poses in the session's world frame). `tsdf` is the map to render hints from and fuse into
    (a stored map in revisit mode, in its own world frame; `aligner`: see the module docstring)."""

    def __init__(self, model: DepthModel, mode: str = "incremental", tsdf: Optional[TsdfMap] = None,
                 keep_keyframes: bool = False, hint_band_px: int = 0, aligner=None, marker=None,
                 stored_markers: Optional[dict] = None, landmarks=None, landmarks_alongside: bool = True,
                 revise_in_line: bool = False, pose_refiner=None, map_scale: Optional[MapScaleConfig] = None,
                 hints_from_elsewhere: bool = False, hint_min_confidence: Optional[float] = None):
        hint_min_confidence = HINT_MIN_CONFIDENCE if hint_min_confidence is None else float(hint_min_confidence)
        if not 0.0 <= hint_min_confidence <= 1.0:
            raise ValueError(f"hint_min_confidence must be a TSDF weight in [0, 1], got {hint_min_confidence}")
        if mode not in MODES or mode == "offline":
            raise ValueError(f"streaming mode must be one of {[m for m in MODES if m != 'offline']}, "
                             f"got {mode!r} (offline runs through run_offline)")
        self.model = model
        self.mode = mode
        self.tsdf = tsdf if tsdf is not None else TsdfMap()
        self.buffer = KeyframeBuffer()
        self.stats = PipelineStats()
        self.keep_keyframes = keep_keyframes
        self.kept: list[_KF] = []
        self.hint_band_px = hint_band_px
        self.hint_min_confidence = hint_min_confidence  # incremental: weaker voxels give no hint
        self.decay = REVISIT_CONFLICT_DECAY if mode == "revisit" else 1.0
        if aligner is not None and mode != "revisit":
            raise ValueError("an aligner is only used in revisit mode")
        self.aligner = aligner
        # map_T_session (4x4, metres): None while the aligner has not accepted one
        self.map_T_session: Optional[np.ndarray] = (None if aligner is not None or (mode == "revisit" and stored_markers)
                                                     else np.eye(4))
        # predicted before the alignment, not fused yet: (keyframe, its model inputs for a re-prediction)
        self.pending: list[tuple[Keyframe, tuple]] = []
        self.revised: list[Keyframe] = []   # re-predicted with the stored hint once aligned; drained by the caller
        self.repredicted = 0
        # accepted, not re-predicted yet: one per frame that brings no keyframe work (a live
        # pipeline would wait for frames there), so no keyframe waits for 4-5 extra predicts;
        # `revise_in_line`: all at once, in the frame that brought the acceptance (the baseline)
        self._to_revise: list[tuple[Keyframe, tuple]] = []
        self.revise_in_line = revise_in_line
        self.relocalisation_failed = False
        self.aligned_at_keyframe: Optional[int] = None   # predicted keyframes before acceptance
        # optional marker anchor (`edge_app.marker`): observed in every posed frame (per-frame
        # cost, stage "marker"); in revisit a marker of the stored map aligns the session
        self.marker = marker
        self.stored_markers = stored_markers or {}
        self.aligned_by: Optional[str] = None              # "marker", "visual" or "geometry"
        self.marker_alignment: Optional[dict] = None
        # optional `visual_reloc.LandmarkBuilder`: every keyframe's features are triangulated
        # into the session's landmarks (stage "landmarks") and, before an alignment, handed
        # to the aligner (stage "visual"), in the background after the keyframe's depth
        # (`landmarks_alongside=False`: in line before it, the baseline that `bench pipeline`
        # compares with, and reproducible replays; see `_submit_landmarks`)
        self.landmarks = landmarks
        self.landmarks_alongside = landmarks_alongside
        self._landmark_jobs: deque = deque()    # Futures, in the order submitted (and run: one worker)
        self.pose_refiner = pose_refiner        # optional `source_poses.SourcePoseRefiner` (stage "source_poses")
        self.map_scale = map_scale              # optional `map_scale.MapScaleConfig` (stage "map_scale")
        self.hints_from_elsewhere = hints_from_elsewhere   # the hints come from another map (offline pass 2)

    @property
    def revisions_due(self) -> int:
        """Keyframes from before the accepted alignment still to be predicted again."""
        return len(self._to_revise)

    def wait_landmarks(self) -> None:
        """Wait for the landmarks being made in the background (re-raising their error), record
        their time, and settle a visual alignment accepted on them; call before reading
        `landmarks`. Once a keyframe's depth is fused, its landmarks (and before an alignment,
        the visual aligner's attempt on them) are made in a worker thread while the next frames
        come in; each frame collects the jobs that have ended (`_collect_landmarks`)."""
        self._collect_landmarks(block=True)

    def _collect_landmarks(self, block: bool, keep: int = 0) -> None:
        """Join the landmark jobs that have ended (`block`: all but the newest `keep`), in
        order; a visual alignment accepted in them takes effect here, in this thread."""
        jobs = self._landmark_jobs
        while len(jobs) > keep and (block or jobs[0].done()):
            lm_ms, visual_ms = jobs.popleft().result()
            self.stats.add_time("landmarks", lm_ms)
            if visual_ms is not None:
                self.stats.add_time("visual", visual_ms)
        self._settle_if_accepted()

    def _settle_if_accepted(self) -> None:
        """An aligner accepted outside `_align` (a visual attempt, maybe in the landmark worker)."""
        if self.map_T_session is None and self.aligner is not None and self.aligner.accepted is not None:
            self._settle(accepted=True, by=self._accepted_by())

    def _accepted_by(self) -> str:
        """Which aligner accepted: `FirstAccepted.accepted_by`, else the aligner's own kind."""
        return getattr(self.aligner, "accepted_by", None) or getattr(self.aligner, "by", "geometry")

    def process(self, frame: Frame) -> Optional[Keyframe]:
        st = self.stats
        st.frames += 1
        if self._landmark_jobs:
            self._collect_landmarks(block=False)
        if not frame.has_valid_pose:
            st.no_pose += 1
            before = self.buffer.cleared
            self.buffer.lost()
            if self.buffer.cleared != before:
                st.buffer_cleared += 1
            self._revise_next()
            return None
        t: dict = {}
        T = np.asarray(frame.world_T_cam, np.float64)
        if self.marker is not None and self.marker.wants_more:
            self._observe_marker(frame, T)
        t0 = t_start = time.perf_counter()
        self.buffer.tracking()
        is_kf = self.buffer.is_keyframe(T)
        t["keyframe"] = (time.perf_counter() - t0) * 1000
        if not is_kf and not self.buffer.needs_padding(self.model.sources):
            self._revise_next()
            return None
        t0 = time.perf_counter()
        prep = self.model.prepare(frame.rgb_hw3, frame.K_33)
        feats = self.model.encode(prep)
        t["encoder"] = (time.perf_counter() - t0) * 1000
        st.add_time("encoder", t["encoder"])        # every encode counts, padding frames too
        item = _Source(feats)
        if not is_kf:                   # only kept to pad the sources of the first keyframes
            self.buffer.pad(T, item, self.model.sources)     # (unchecked: no features, no depth)
            return None
        st.keyframes += 1
        t0 = time.perf_counter()
        sources = self.buffer.take(frame.frame_id, T, item, self.model.sources)
        if self.keep_keyframes:
            self.kept.append(_KF(frame.frame_id, T, prep, feats, item))
        t["keyframe"] += (time.perf_counter() - t0) * 1000
        if self.pose_refiner is not None:       # every keyframe: later ones check against it
            t0 = time.perf_counter()
            item.features = self.pose_refiner.features(frame.rgb_hw3, frame.K_33, T)
            sources = [(self._source_pose(item, p, s), s) for p, s in sources]
            t["source_poses"] = (time.perf_counter() - t0) * 1000
        background = False
        if self.landmarks is not None:          # every keyframe, also one without sources yet
            if not self.landmarks_alongside:
                self.wait_landmarks()           # the previous keyframe's first, so they are added in order
                self._observe_features(frame, T, t, self._shared_features(item))
            else:                               # after this keyframe's depth
                background = True
        try:
            if not sources:
                st.no_sources += 1
                return None
            src_poses, src_feats = [p for p, _ in sources], [x.feats_chw for _, x in sources]
            kf = self._predict(frame.frame_id, prep, feats, T, src_feats, src_poses,
                               hint=self.mode != "no-hint" and self.map_T_session is not None,
                               min_conf=self.hint_min_confidence if self.mode == "incremental" or self.relocalisation_failed
                               else 0.0, t=t)
            item.depth_hw, item.K_33 = kf.depth_hw, kf.K_33     # for the keyframes that take it as a source
            self._fuse(kf, t, redo=(prep, feats, src_feats, src_poses))
        finally:
            if background:                      # made while the next frames come in
                self._submit_landmarks(frame, T, self._shared_features(item))
        st.predicted += 1
        for k, v in t.items():
            if k != "encoder":
                st.add_time(k, v)
        # wall clock, not the sum of the stages: it includes any wait for the previous
        # keyframe's landmarks, made in the background
        st.keyframe_total_ms.append((time.perf_counter() - t_start) * 1000)
        st.hint_coverage.append(kf.hint_coverage)
        return kf

    def _source_pose(self, cur: _Source, world_T_src: np.ndarray, src: _Source) -> np.ndarray:
        """The source's pose as the depth model is to see it for this keyframe (counted by
        outcome in `stats.source_poses`); padding frames have no features and stay as given."""
        if src.features is None:
            status, pose = "unchecked", world_T_src
        else:
            pose, check = self.pose_refiner.refine(cur.features, src.features, src.depth_hw, src.K_33)
            status = check.status
        self.stats.source_poses[status] = self.stats.source_poses.get(status, 0) + 1
        return pose

    def _predict(self, frame_id, prep, feats, T, src_feats, src_poses, hint: bool, min_conf: float, t: dict,
                 hint_map: Optional[TsdfMap] = None) -> Keyframe:
        K_out = self.model.output_K(prep)
        w, h = self.model.output_wh
        hint_d = hint_c = None
        if hint:
            t0 = time.perf_counter()
            src_map = hint_map if hint_map is not None else self.tsdf
            T_map = T if hint_map is not None else self.map_T_session @ T
            hint_d, hint_c = src_map.render(K_out, T_map, (w, h), min_confidence=min_conf,
                                            silhouette_band_px=self.hint_band_px)
            t["hint_render"] = (time.perf_counter() - t0) * 1000
        t0 = time.perf_counter()
        depth = self.model.predict(prep, feats, src_feats, T, src_poses, hint_d, hint_c)
        t["predict"] = (time.perf_counter() - t0) * 1000
        factor = None
        if self.map_scale is not None and hint_d is not None:
            t0 = time.perf_counter()
            depth, factor = scale_to_map(depth, hint_d, self.map_scale)
            t["map_scale"] = (time.perf_counter() - t0) * 1000
            if factor is not None:
                self.stats.map_scales.append(factor)
        cov = float(np.count_nonzero(hint_d) / hint_d.size) if hint_d is not None else 0.0
        return Keyframe(frame_id, depth, K_out, T, cov, t, factor)

    def _to_fuse(self, kf: Keyframe) -> np.ndarray:
        """The depth a keyframe adds to the map. A map that gives this session's hints and is its
        own takes the model's own prediction: fused scaled, each keyframe is pulled to the map,
        which then locks to its first keyframes' scale (ICL-NUIM, README "Scale to the map"). A
        stored map (a revisit's, which decays where an observation disagrees) takes the scaled
        one, which agrees with it; so does a map that gives no hints (offline pass 2's)."""
        return kf.depth_hw if self.decay < 1.0 or self.hints_from_elsewhere else kf.model_depth_hw

    def _fuse(self, kf: Keyframe, t: dict, redo=None) -> None:
        if self.map_T_session is None:
            self._align(kf, t, redo)
            return
        t0 = time.perf_counter()
        self.tsdf.integrate(self._to_fuse(kf), kf.K_33, self.map_T_session @ kf.world_T_cam, conflict_decay=self.decay)
        t["fusion"] = (time.perf_counter() - t0) * 1000

    def _shared_features(self, item: _Source):
        """The keyframe's ORB features for its landmarks where the source-pose check made them
        with the same settings (one extraction, 5-6 ms, instead of two)."""
        if item.features is not None and same_features(self.pose_refiner.config.features, self.landmarks.config):
            return item.features
        return None

    def _submit_landmarks(self, frame: Frame, T: np.ndarray, features=None) -> None:
        """The keyframe's landmarks, and before an alignment the visual aligner's attempt on
        them, in the landmark worker. Why there: ORB, matching and the aligner's PnP and ray
        casts release the GIL, so they run while the next frames come in instead of holding
        up this keyframe's depth (before an alignment they took 30-100 ms per keyframe in the
        7-Scenes revisit; `bench pipeline` measures the landmarks alone). A visual acceptance
        then takes effect at the first frame after its job ends. At most 2 jobs wait."""
        self._collect_landmarks(block=True, keep=1)
        # copies: the caller may reuse the frame's buffers once `process` returns
        self._landmark_jobs.append(worker("landmarks").submit(
            self._make_landmarks, frame.rgb_hw3.copy(), np.array(frame.K_33), T.copy(), self._aligner_observes(),
            features))

    def _aligner_observes(self) -> bool:
        """A keyframe's features go to the aligner: before an alignment, to one that reads them."""
        return self.map_T_session is None and self.aligner is not None and hasattr(self.aligner, "observe")

    def _make_landmarks(self, rgb_hw3, K_33, T, observe: bool, features=None):
        """(landmarks ms, visual attempt ms or None), in the landmark worker."""
        lm_ms, features = self._add_landmarks(rgb_hw3, K_33, T, features)
        if not observe or self.aligner.done:    # done: e.g. accepted in the job before this one
            return lm_ms, None
        t0 = time.perf_counter()
        self.aligner.observe(features)
        return lm_ms, (time.perf_counter() - t0) * 1000

    def _observe_features(self, frame: Frame, T: np.ndarray, t: dict, features=None) -> None:
        """In line: triangulate the keyframe's features into the session's landmarks; before
        an alignment, give them to the aligner (a visual aligner can accept here, so this very
        keyframe already gets the stored map's hint)."""
        t0 = time.perf_counter()
        t["landmarks"], visual_ms = self._make_landmarks(frame.rgb_hw3, frame.K_33, T, self._aligner_observes(), features)
        if visual_ms is not None:
            self._settle_if_accepted()
            t["visual"] = (time.perf_counter() - t0) * 1000 - t["landmarks"]     # the attempt and what it settles

    def _add_landmarks(self, rgb_hw3: np.ndarray, K_33: np.ndarray, T: np.ndarray, features=None):
        """(ms, features): the keyframe's features triangulated into the session's landmarks."""
        t0 = time.perf_counter()
        features = self.landmarks.add_keyframe(rgb_hw3, K_33, T, features)
        return (time.perf_counter() - t0) * 1000, features

    def _observe_marker(self, frame: Frame, T: np.ndarray) -> None:
        t0 = time.perf_counter()
        self.marker.observe(frame.rgb_hw3, frame.K_33, T)
        if self.map_T_session is None and self.stored_markers:
            a = self.marker.alignment_to(self.stored_markers)
            if a is not None:
                self.marker_alignment = a
                self._settle(accepted=True, map_T_session=a["map_T_session"], by="marker")
        self.stats.add_time("marker", (time.perf_counter() - t0) * 1000)

    def finish(self) -> None:
        """End of the session: the last landmarks are waited for, so is an aligner's work in
        flight (an alignment it accepts still serves the kept keyframes, which then land in
        `revised`), and keyframes still waiting for an alignment go into a map of their own
        (the stored map stays as it was)."""
        self.wait_landmarks()
        if self.aligner is not None and hasattr(self.aligner, "finish"):
            self.aligner.finish()
            if self.map_T_session is None and self.aligner.accepted is not None:
                self._settle(accepted=True, by=self._accepted_by())
        if self.map_T_session is None:
            self._settle(accepted=False)
        while self._to_revise:
            self._revise_next()

    def _settle(self, accepted: bool, map_T_session=None, by: str = "geometry") -> None:
        """Alignment found (or not): fuse the kept keyframes. Found: each is first predicted
        again with the stored map's hint (its prepared image, features and sources were kept),
        and the new prediction replaces it in `revised`: the first keyframes of a revisit
        then get the stored map's benefit too, for one extra predict each, made by
        `_revise_next` (here when `revise_in_line`)."""
        if accepted:
            if map_T_session is None:
                map_T_session = self.aligner.accepted.map_T_session
            self.map_T_session = np.asarray(map_T_session, np.float64)
            self.aligned_at_keyframe = len(self.pending)
            self.aligned_by = by
            if by == "marker" and self.aligner is not None and hasattr(self.aligner, "cancel"):
                self.aligner.cancel()           # their work in flight stops
        else:
            self.relocalisation_failed = True
            self.tsdf = TsdfMap(self.tsdf.config)
            self.map_T_session = np.eye(4)      # from now on "the map" is the session's own
            self.decay = 1.0
        for k, redo in self.pending:
            if accepted and redo is not None and self.mode != "no-hint":
                self._to_revise.append((k, redo))
            else:
                self.tsdf.integrate(self._to_fuse(k), k.K_33, self.map_T_session @ k.world_T_cam,
                                    conflict_decay=self.decay)
        self.pending.clear()
        while self.revise_in_line and self._to_revise:
            self._revise_next()

    def _revise_next(self) -> None:
        """Predict the oldest keyframe kept from before the alignment again, with the stored
        map's hint, fuse it and hand it over in `revised` (stage "revise")."""
        if not self._to_revise:
            return
        t0 = time.perf_counter()
        k, (prep, feats, src_feats, src_poses) = self._to_revise.pop(0)
        k = self._predict(k.frame_id, prep, feats, k.world_T_cam, src_feats, src_poses, hint=True, min_conf=0.0, t={})
        self.tsdf.integrate(self._to_fuse(k), k.K_33, self.map_T_session @ k.world_T_cam, conflict_decay=self.decay)
        self.revised.append(k)
        self.repredicted += 1
        self.stats.add_time("revise", (time.perf_counter() - t0) * 1000)

    def _align(self, kf: Keyframe, t: dict, redo=None) -> None:
        """Before an accepted alignment: keep the keyframe aside and give it to the aligner;
        on acceptance fuse the kept keyframes into the stored map through the alignment, on
        giving up into a fresh map in the session's frame."""
        t0 = time.perf_counter()
        self.pending.append((kf, redo))
        if self.aligner is None:        # marker only: wait for the marker
            return
        self.aligner.add_keyframe(kf.depth_hw, kf.K_33, kf.world_T_cam)
        t["relocalise"] = t.get("relocalise", 0.0) + (time.perf_counter() - t0) * 1000
        if self.aligner.accepted is None and not self.aligner.gave_up:
            return
        t0 = time.perf_counter()
        self._settle(accepted=self.aligner.accepted is not None,
                     by=self._accepted_by())
        t["relocalise"] += (time.perf_counter() - t0) * 1000    # re-predictions and fusion of the kept keyframes


def run_offline(frames: Iterable[Frame], model: DepthModel, on_pass: Optional[Callable[[str], None]] = None,
                hint_band_px: int = 0, pose_refiner=None, map_scale: Optional[MapScaleConfig] = None
                ) -> tuple[list[Keyframe], "DepthPipeline", "DepthPipeline"]:
    """Offline two-pass mode. Pass 1: the no-hint pipeline over all frames, building a TSDF.
    Pass 2: every keyframe again, with the pass-1 TSDF as the hint (no confidence threshold:
    the whole sequence is fused) and its sources chosen among all other keyframes, past and
    future; prepared images and encoder features come from pass 1. Pass-2 predictions are
    fused into a new TSDF (the run's map). Returns the pass-2 keyframes, the pass-1 pipeline
    (pass-1 timings, its TSDF) and the pass-2 pipeline (pass-2 timings, the run's TSDF).
    With a `pose_refiner` both passes check their sources' poses, pass 2 against pass 1's depth;
    with `map_scale` pass 2 scales each prediction to the pass-1 TSDF's render (and fuses it so)."""
    p1 = DepthPipeline(model, "no-hint", keep_keyframes=True, hint_band_px=hint_band_px, pose_refiner=pose_refiner)
    for f in frames:
        p1.process(f)
    if on_pass:
        on_pass("pass 2")
    kfs = p1.kept
    out = []
    p2 = DepthPipeline(model, "incremental", hint_band_px=hint_band_px,   # its TSDF collects pass 2
                       pose_refiner=pose_refiner, map_scale=map_scale, hints_from_elsewhere=True)
    for i, k in enumerate(kfs):
        others = [j for j in range(len(kfs)) if j != i]
        if not others:
            continue
        t: dict = {}
        t0 = time.perf_counter()
        order = sorted(others, key=lambda j: source_penalty(k.world_T_cam, kfs[j].world_T_cam))
        src = [order[n % len(order)] for n in range(model.sources)]
        t["keyframe"] = (time.perf_counter() - t0) * 1000
        poses = [kfs[j].world_T_cam for j in src]
        if pose_refiner is not None:
            t0 = time.perf_counter()
            poses = [p2._source_pose(k.source, kfs[j].world_T_cam, kfs[j].source) for j in src]
            t["source_poses"] = (time.perf_counter() - t0) * 1000
        kf = p2._predict(k.frame_id, k.prep, k.feats_chw, k.world_T_cam, [kfs[j].feats_chw for j in src],
                         poses, hint=True, min_conf=0.0, t=t, hint_map=p1.tsdf)
        p2._fuse(kf, t)
        for name, v in t.items():
            p2.stats.add_time(name, v)
        p2.stats.keyframe_total_ms.append(sum(t.values()))
        p2.stats.hint_coverage.append(kf.hint_coverage)
        p2.stats.predicted += 1
        out.append(kf)
    p2.stats.frames, p2.stats.keyframes = p1.stats.frames, p1.stats.keyframes
    p2.stats.no_pose, p2.stats.buffer_cleared = p1.stats.no_pose, p1.stats.buffer_cleared
    return out, p1, p2
