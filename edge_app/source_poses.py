"""Source poses checked against the images, and refined where they disagree (issue 4).

Why: the cost volume needs each source's pose relative to the keyframe to a fraction of a
pixel, and the poses given (VIO on the OAK, a dataset's own trajectory) are not always that
good. On the 7-Scenes dev frames the images of 4 of the 15 keyframes agree with a depth
1.18-1.38x the ground truth through their poses (`edge-app eval consistency`), and a network
that reads its cost volume correctly is that far off there.

- **Check** (needs no depth): ORB features of the keyframe and the source (the landmarks'
  features, `visual_reloc.extract_features`) are matched (`match_features`: the landmarks
  then reuse the match with the keyframe before); an essential matrix fitted to the
  matches (OpenCV's USAC: 1-4 ms per source, its classic RANSAC 7-30 ms) picks the inliers.
  The given pose passes if their median Sampson distance under it is at most
  `max_epipolar_px` or `epipolar_ratio` times that under the fitted matrix. Exact poses give
  0.1-0.6 px on rendered rooms; the 7-Scenes poses give 0.3-4 px. (A fundamental matrix was
  tried first: on a rendered room with exact poses its inliers held matches that only a wrong
  geometry explains, in 3 of 36 checks.) A quick pass comes first, without the fit: 40 % of all
  the matches (inliers or not) within 0.8 px of the given pose's epipolar lines. Of the sources
  checked on 7-Scenes and ICL-NUIM it passed 10 of 12 and 109 of 117 that the full test
  passes, and none that it fails; it saves the fit (3-4 ms) where VIO is good.
- **Refine** (only where the check fails), `method`:
  - "pnp" (the default): the keyframe's pose against the source's matched features, lifted to
    3D with the source keyframe's own predicted depth (the model's earlier output), by
    Levenberg-Marquardt from the given pose on the matches within shrinking reprojection bands
    (`pnp_bands_px`). Why seeded, not RANSAC: the given pose is close (within the move limits
    or it is rejected anyway), and a sampled pose from noisy predicted depth was not; OpenCV's
    EPnP RANSAC took 13 ms per call (its 500 iterations when the depth fits badly), depended on
    OpenCV's global random state, and left a 3 degree jump in a rendered room as it was; from
    the given pose it takes a median 1.1 ms and mends it (README). Why only where the check fails: the
    depth carries the model's own scale error, which PnP turns into the pose; refining every
    source took a rendered room with exact poses from Abs Rel .098 to .24.
  - "epipolar": the given pose's rotation and translation direction moved to minimise the
    Sampson distances (`epipolar_refine`), its baseline length kept; needs no depth.
  Either pose is used only if the images agree with it (the same test) at least
  `epipolar_ratio` times better than with the given one, and if it moved the source by no more
  than a VIO error could (`max_rotation_change_deg`, `max_translation_change`). On 7-Scenes
  "pnp" helps and "epipolar" does not; after a pose jump in a rendered room it is the other way
  round (README, "Source poses checked against the images").
- **Length** (either method, where the source has depth): the baseline's length, which the
  epipolar test cannot see, against the source's predicted depth relative to the usual fit of
  recent agreeing sources (`_length_checked`); on 7-Scenes it mends the two keyframes whose
  sources agree in direction but are 1.2-1.6x too long.

Only the relative poses the depth model sees change; the keyframe's own pose (hints, fusion,
landmarks) stays as given. OpenCV does the features, matching, essential matrix and PnP; the
Sampson distance is written here because OpenCV has it only one point pair at a time.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from .geometry import invert_T, project_camera, rotation_angle_deg, skew
from .visual_reloc import FrameFeatures, VisualConfig, extract_features, match_features


METHODS = ("pnp", "epipolar")


@dataclass(frozen=True)
class SourcePoseConfig:
    """Pixels are at the feature scale (`features.feature_width_px`, 640 by default)."""

    features: VisualConfig = VisualConfig()
    ratio: float = 0.8                   # Lowe ratio test on Hamming distances
    min_matches: int = 30                # fewer: the pose is kept unchecked
    quick_fraction: float = 0.4          # the given pose passes at once if this fraction of the matches...
    quick_px: float = 0.8                # ...lies within this Sampson distance of it (no fit needed)
    fit_px: float = 1.0                  # RANSAC threshold of the fitted essential matrix
    max_epipolar_px: float = 1.0         # the given pose passes below this median Sampson distance...
    epipolar_ratio: float = 2.0          # ...or below this many times the fitted geometry's
    pnp_bands_px: tuple = (30.0, 10.0, 4.0)   # LM on the matches within each in turn (3 degrees: 27 px at f 525)...
    pnp_reproj_px: float = VisualConfig.pnp_reproj_px     # ...then within this (3 px, as the visual aligner's)
    min_pnp_inliers: int = 30
    min_depth_m: float = 0.1
    max_rotation_change_deg: float = 4.0
    max_translation_change: tuple = (0.05, 0.5)   # metres, and times the baseline: the larger
    method: str = "pnp"                  # or "epipolar" (see the module docstring)
    baseline_gain: float = 2.0           # a pose that agrees is rescaled if its best length reprojects this much better...
    baseline_scales: tuple = (0.5, 2.0)  # ...than the usual (below; lengths searched: times the given; 0 gain = off)
    baseline_min_change: float = 1.25    # ...and only if its best length is this many times off the usual (either way)
    baseline_history: tuple = (8, 40)    # the usual: the median best length of the last 40 agreeing poses, once 8 are in


@dataclass
class SourceCheck:
    """What happened to one source's pose: `status` is "agrees", "refined", "rescaled" (its
    baseline's length, `SourcePoseRefiner._length_checked`), or why it was kept as given:
    unchecked ("few matches") or unrefined ("no depth", "pnp failed", "refine rejected")."""
    status: str
    matches: int = 0
    given_px: float = float("nan")       # median Sampson distance of the fit's inliers under the given pose
                                         # (after a quick pass: that `quick_fraction` quantile of all matches)
    fitted_px: float = float("nan")      # ... under the fitted essential matrix
    refined_px: float = float("nan")     # ... under the refined pose
    pnp_inliers: int = 0
    rotation_change_deg: float = 0.0
    translation_change_m: float = 0.0
    length_scale: float = 1.0            # the baseline length that fits the source's depth best, times the used one


def sampson_px(x_cur_n2: np.ndarray, x_src_n2: np.ndarray, E_33: np.ndarray, f_px: float) -> np.ndarray:
    """Sampson distances (pixels at focal length `f_px`) of matched normalised image points
    (x = K^-1 u) under an essential matrix with x_src^T E x_cur = 0."""
    a = np.hstack([x_cur_n2, np.ones((len(x_cur_n2), 1))])
    b = np.hstack([x_src_n2, np.ones((len(x_src_n2), 1))])
    Ea, Etb = a @ E_33.T, b @ E_33
    num = np.sum(b * Ea, axis=1) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * f_px


def essential_of(src_T_cur: np.ndarray) -> np.ndarray:
    """E = [t]x R of a relative pose (x_src^T E x_cur = 0)."""
    return skew(src_T_cur[:3, 3]) @ src_T_cur[:3, :3]


def _normalised(K_33: np.ndarray, uv_n2: np.ndarray) -> np.ndarray:
    return (uv_n2 - K_33[:2, 2]) / np.array([K_33[0, 0], K_33[1, 1]])


def _exp_so3(w_3: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(w_3, np.float64).reshape(3, 1))[0]


def epipolar_refine(x_cur_n2: np.ndarray, x_src_n2: np.ndarray, src_T_cur: np.ndarray, f_px: float,
                    iterations: int = 15) -> np.ndarray:
    """src_T_cur moved to minimise the matches' Sampson distances (Levenberg-Marquardt, numerical
    Jacobian): its rotation and the direction of its translation, whose length stays as given
    (epipolar geometry has no scale). Written here: OpenCV refines an essential matrix only
    inside its RANSAC, not from a given pose."""
    R0, t0 = src_T_cur[:3, :3], src_T_cur[:3, 3]
    n = np.linalg.norm(t0)
    with_direction = n > 1e-9
    # two directions orthogonal to t for its update
    basis = np.linalg.svd(t0[None] / max(n, 1e-12))[2][1:] if with_direction else np.zeros((0, 3))

    def pose(p):
        R = _exp_so3(p[:3]) @ R0
        t = t0
        if with_direction:
            d = t0 / n + basis.T @ p[3:5]
            t = d / np.linalg.norm(d) * n
        return R, t

    def res(p):
        R, t = pose(p)
        r = sampson_px(x_cur_n2, x_src_n2, skew(t) @ R, f_px)
        return np.minimum(r, 3.0)        # a robust cap: the few inliers far off pull no harder than 3 px

    p = np.zeros(5 if with_direction else 3)
    lam, r = 1e-3, res(p)
    for _ in range(iterations):
        J = np.stack([(res(p + e) - r) / 1e-6 for e in np.eye(len(p)) * 1e-6], axis=1)
        A, g = J.T @ J, J.T @ r
        step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
        r_new = res(p + step)
        if r_new @ r_new < r @ r:
            p, r, lam = p + step, r_new, lam * 0.3
        else:
            lam *= 10
    R, t = pose(p)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    return out


class SourcePoseRefiner:
    """`features` once per keyframe (before its depth); `refine` per source, with the
    source keyframe's predicted depth when there is one. One per session: it keeps the recent
    baseline lengths that fit the predicted depth (`_length_checked`)."""

    def __init__(self, config: SourcePoseConfig = SourcePoseConfig()):
        if config.method not in METHODS:
            raise ValueError(f"source pose method must be one of {METHODS}, got {config.method!r}")
        self.config = config
        self._orb = cv2.ORB_create(nfeatures=config.features.n_features)
        # best length / given, of the recent poses that agree
        self._usual_scales: deque = deque(maxlen=config.baseline_history[1])

    def features(self, rgb_hw3: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray) -> FrameFeatures:
        return extract_features(rgb_hw3, K_33, world_T_cam, self.config.features, self._orb)

    def refine(self, cur: FrameFeatures, src: FrameFeatures, src_depth_hw: Optional[np.ndarray] = None,
               src_depth_K_33: Optional[np.ndarray] = None) -> tuple[np.ndarray, SourceCheck]:
        """(world_T_src to give the depth model for this keyframe, what was done). The poses
        are the features' own (`world_T_cam`, metres, OpenCV axes); the depth is the source's
        prediction (metres, 0 or NaN = none) with its K. Only the source moves, so that its pose
        relative to the keyframe is the checked one; the keyframe stays where it was."""
        given = invert_T(src.world_T_cam) @ cur.world_T_cam          # src_T_cur
        m = match_features(cur, src, self.config.ratio)    # the landmarks reuse the one with the keyframe before
        if len(m) < self.config.min_matches:
            return src.world_T_cam, SourceCheck("few matches", len(m))
        uv_cur, uv_src = cur.pts_n2[m[:, 0]].astype(np.float64), src.pts_n2[m[:, 1]].astype(np.float64)
        x_cur, x_src = _normalised(cur.K_33, uv_cur), _normalised(src.K_33, uv_src)
        X_src, uv = (self._lifted(x_src, uv_cur, src_depth_hw, src_depth_K_33) if src_depth_hw is not None
                     and src_depth_K_33 is not None else (np.zeros((0, 3)), np.zeros((0, 2))))
        used, check = self._epipolar_checked(given, cur.K_33, x_cur, x_src, X_src, uv)
        if check.status != "few matches":
            used = self._length_checked(used, given, check, X_src, uv, cur.K_33)
        return (src.world_T_cam if used is given else cur.world_T_cam @ invert_T(used)), check

    def _epipolar_checked(self, given, K_cur_33, x_cur, x_src, X_src, uv_lifted) -> tuple[np.ndarray, SourceCheck]:
        """(src_T_cur to use: `given` itself where it agrees or cannot be mended, the check);
        `X_src`, `uv_lifted`: the matches with a source depth (`_lifted`), for PnP."""
        cfg = self.config
        f_px = float(K_cur_33[0, 0])
        E_given = essential_of(given)
        quick_px = float(np.quantile(sampson_px(x_cur, x_src, E_given, f_px), cfg.quick_fraction))
        if quick_px <= cfg.quick_px:
            return given, SourceCheck("agrees", len(x_cur), given_px=quick_px)
        try:
            E, inl = cv2.findEssentialMat(x_cur, x_src, np.eye(3), cv2.USAC_FAST, 0.999, cfg.fit_px / f_px)
        except cv2.error:                  # degenerate point sets
            E, inl = None, None
        if E is None or E.shape[0] < 3 or inl is None or int(inl.sum()) < cfg.min_matches:
            return given, SourceCheck("few matches", len(x_cur))
        inl = inl.ravel().astype(bool)
        sampson = lambda E_33: float(np.median(sampson_px(x_cur[inl], x_src[inl], E_33, f_px)))
        given_px, fitted_px = sampson(E_given), sampson(E[:3])
        check = SourceCheck("agrees", len(x_cur), given_px, fitted_px)
        agrees = lambda px: px <= cfg.max_epipolar_px or px <= cfg.epipolar_ratio * fitted_px
        if agrees(given_px):
            return given, check
        if cfg.method == "pnp":
            refined = self._pnp(check, given, X_src, uv_lifted, K_cur_33)
            if refined is None:
                return given, check
        else:
            refined = epipolar_refine(x_cur[inl], x_src[inl], given, f_px)
        check.refined_px = sampson(essential_of(refined))
        check.rotation_change_deg = rotation_angle_deg(refined[:3, :3] @ given[:3, :3].T)
        check.translation_change_m = float(np.linalg.norm(refined[:3, 3] - given[:3, 3]))
        if (not agrees(check.refined_px) or check.refined_px * cfg.epipolar_ratio > given_px
                or check.rotation_change_deg > cfg.max_rotation_change_deg
                or check.translation_change_m > self._max_move_m(given)):
            check.status = "refine rejected"     # e.g. the depth misled PnP
            return given, check
        check.status = "refined"
        return refined, check

    def _max_move_m(self, given) -> float:
        lim = self.config.max_translation_change
        return max(lim[0], lim[1] * float(np.linalg.norm(given[:3, 3])))

    def _lifted(self, x_src, uv_cur, src_depth_hw, src_depth_K_33) -> tuple[np.ndarray, np.ndarray]:
        """The matched features of the source in 3D (its camera frame, metres) from its predicted
        depth, and their pixels in the keyframe: only those with a depth."""
        h, w = src_depth_hw.shape
        uv_d = x_src @ np.asarray(src_depth_K_33)[:2, :2].T + np.asarray(src_depth_K_33)[:2, 2]
        col, row = np.floor(uv_d[:, 0] + 0.5).astype(int), np.floor(uv_d[:, 1] + 0.5).astype(int)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        z = np.zeros(len(x_src))
        z[inside] = np.nan_to_num(src_depth_hw[row[inside], col[inside]])
        ok = z > self.config.min_depth_m
        return np.hstack([x_src[ok], np.ones((int(ok.sum()), 1))]) * z[ok, None], uv_cur[ok]

    def _length_checked(self, used, given, check: SourceCheck, X_src_n3, uv_cur_n2, K_cur_33) -> np.ndarray:
        """src_T_cur `used` with its baseline length checked against the source's predicted depth.
        Why: a pose whose epipolar geometry agrees can still have the wrong length, which the images
        alone do not show, and a cost volume then puts everything that many times too far or near
        (two 7-Scenes dev keyframes: 1.4x). The source's depth shows it, up to the model's own
        scale error: the length along `used`'s direction that reprojects the lifted features best
        (a grid over `baseline_scales`, errors capped at `pnp_reproj_px`), against the usual best
        length of the recent poses that agreed (`baseline_history`), which carries the model's
        scale error and not a pose's. Rescaled to the length over the usual ("rescaled") if that is
        `baseline_min_change` off, has a median reprojection error `baseline_gain` times lower than
        the usual length has, and leaves the source within the move limits of `given`. Measuring
        against the usual length, not 1, matters: on a rendered room with exact poses, where the
        model was 0.94x too near, rescaling to the best length itself compounded from keyframe to
        keyframe down to 0.77x (README)."""
        cfg = self.config
        if cfg.baseline_gain <= 0 or len(X_src_n3) < cfg.min_pnp_inliers:
            return used
        usual = float(np.median(self._usual_scales)) if len(self._usual_scales) >= cfg.baseline_history[0] else None
        R, t = used[:3, :3], used[:3, 3]
        scales = np.append(np.exp(np.linspace(*np.log(cfg.baseline_scales), 71)), usual or 1.0)
        X_cur = (X_src_n3[None] - scales[:, None, None] * t) @ R        # R^T (X - s t), per scale
        uv, z = project_camera(K_cur_33, X_cur.reshape(-1, 3))
        err = np.linalg.norm(uv.reshape(X_cur.shape[:2] + (2,)) - uv_cur_n2, axis=2)
        err[z.reshape(X_cur.shape[:2]) <= 1e-6] = np.inf
        k = int(np.argmin(np.minimum(err, cfg.pnp_reproj_px).mean(axis=1)))
        check.length_scale = float(scales[k])
        rescaled = used.copy()
        rescaled[:3, 3] = check.length_scale / (usual or 1.0) * t
        move_m = float(np.linalg.norm(rescaled[:3, 3] - given[:3, 3]))
        if (usual is None or abs(np.log(check.length_scale / usual)) < np.log(cfg.baseline_min_change)
                or np.median(err[k]) * cfg.baseline_gain > np.median(err[-1]) or move_m > self._max_move_m(given)):
            if used is given and check.status == "agrees":      # kept as it agreed: it tells the usual length
                self._usual_scales.append(check.length_scale)
            return used
        check.status, check.translation_change_m = "rescaled", move_m
        return rescaled

    def _pnp(self, check: SourceCheck, given_src_T_cur, X_src, uv, K_cur_33) -> Optional[np.ndarray]:
        """src_T_cur from the given one by PnP of the keyframe's pixels `uv` against the source's
        features lifted by its predicted depth (`_lifted`); None (with `check.status` saying why)
        when that cannot be had."""
        cfg = self.config
        if len(X_src) < cfg.min_pnp_inliers:
            check.status = "no depth"
            return None
        cur_T_src = invert_T(given_src_T_cur)
        rvec, tvec = cv2.Rodrigues(cur_T_src[:3, :3])[0], cur_T_src[:3, 3].reshape(3, 1).copy()

        def within(px: float) -> np.ndarray:
            proj = cv2.projectPoints(X_src, rvec, tvec, K_cur_33, None)[0].reshape(-1, 2)
            return np.linalg.norm(proj - uv, axis=1) < px

        for band_px in cfg.pnp_bands_px + (cfg.pnp_reproj_px,):
            inl = within(band_px)
            if inl.sum() < cfg.min_pnp_inliers:
                check.status = "pnp failed"
                return None
            rvec, tvec = cv2.solvePnPRefineLM(X_src[inl], uv[inl], K_cur_33, None, rvec, tvec)
        check.pnp_inliers = int(within(cfg.pnp_reproj_px).sum())
        if check.pnp_inliers < cfg.min_pnp_inliers:
            check.status = "pnp failed"
            return None
        cur_T_src = np.eye(4)
        cur_T_src[:3, :3] = cv2.Rodrigues(rvec)[0]
        cur_T_src[:3, 3] = tvec.ravel()
        return invert_T(cur_T_src)
