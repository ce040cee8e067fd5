"""Training samples for the DoubleTake network (issue 4).

A `TrainSequence` holds one sequence in memory at the model's sizes: colour at the input size,
ground-truth depth at the output size (1/2), K, poses and, for the hint stage, the rendered
hints. `build_samples` picks each sample's source frames with the runtime's DeepVideoMVS rule
(`edge_app.keyframes`, past keyframes only). `TrainSet` turns (sequence, frame) pairs into
tensors with colour jitter, consistent horizontal flips and the paper's hint mix.

Units: metres; `world_T_cam` 4x4 OpenCV axes; K in pixels of the image it belongs to.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch
from tqdm import tqdm

from edge_app.datasets import open_sequence
from edge_app.frame import scale_K
from edge_app.geometry import scale_baselines
from edge_app.keyframes import KeyframeBuffer, choose_sources
from edge_app.metrics import sample_at_size

# input normalisation, shared with the runtime through the manifest
RGB_MEAN = (0.45, 0.45, 0.45)
RGB_STD = (0.225, 0.225, 0.225)

HINT_NONE, HINT_FULL, HINT_PARTIAL = 0, 1, 2


def normalise_rgb(rgb_hw3: np.ndarray) -> np.ndarray:
    """uint8 HxWx3 RGB -> float32 3xHxW network input."""
    x = rgb_hw3.astype(np.float32) / 255.0
    x = (x - np.float32(RGB_MEAN)) / np.float32(RGB_STD)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


@dataclass
class TrainSequence:
    name: str
    rgb: np.ndarray            # N,H,W,3 uint8 at the input size
    depth: np.ndarray          # N,h,w float32 metres at the output size (0 = none)
    K: np.ndarray              # N,3,3 for the input size
    poses: np.ndarray          # N,4,4 world_T_cam
    hints: dict = field(default_factory=dict)   # {HINT_FULL: (depth N,h,w f16, conf N,h,w f16), ...}

    def __len__(self) -> int:
        return len(self.rgb)


def load_sequence(path, image_wh=(256, 192), progress: bool = False) -> TrainSequence:
    """Read a dataset folder (any reader format) into memory at the model's input size (colour,
    area-resized) and output size (depth, nearest). Frames without a valid pose or depth are
    left out."""
    seq = open_sequence(path)
    W, H = image_wh
    rgbs, depths, Ks, poses = [], [], [], []
    it = range(len(seq))
    for i in (tqdm(it, desc=Path(path).name, leave=False) if progress else it):
        f = seq.read(i)
        if not f.has_valid_pose or f.depth_hw is None:
            continue
        size = f.size_wh
        rgb = f.rgb_hw3 if size == (W, H) else cv2.resize(f.rgb_hw3, (W, H), interpolation=cv2.INTER_AREA)
        d = sample_at_size(f.depth_hw, (W // 2, H // 2))
        rgbs.append(rgb)
        depths.append(np.nan_to_num(d))
        Ks.append(scale_K(f.K_33, size, (W, H)))
        poses.append(f.world_T_cam)
    if len(rgbs) < 2:
        raise ValueError(f"{path}: fewer than 2 frames with pose and depth")
    return TrainSequence(Path(path).name, np.stack(rgbs), np.stack(depths), np.stack(Ks).astype(np.float32),
                         np.stack(poses).astype(np.float64))


def build_samples(seq: TrainSequence, n_sources: int, min_keyframes: int = 2) -> list[tuple[int, list[int]]]:
    """(frame, sources) for every frame that has at least `min_keyframes` earlier keyframes:
    the sources are the best past keyframes by the DVMVS penalty, padded with the frames just
    before it, then repeats (the runtime rule)."""
    buf = KeyframeBuffer()
    out = []
    for i in range(len(seq)):
        T = seq.poses[i]
        if len(buf) >= min_keyframes:
            recent = [j for j in range(i - 1, max(-1, i - 1 - n_sources), -1) if j not in buf.ids]
            idx = choose_sources(T, buf.poses, n_sources, [seq.poses[j] for j in recent])
            ids = [buf.ids[k] if k < len(buf) else recent[k - len(buf)] for k in idx]
            out.append((i, ids))
        buf.offer(i, T)
    return out


def _jitter(rng: np.random.Generator, camera: bool = False):
    """One colour jitter for all images of a sample: brightness, contrast, saturation, per-channel
    gain (white balance). `camera`: also, per image, what a real sensor adds and the renderer
    does not: a soft lens / motion blur (half of the images, sigma 0.3-1.2 px at 256x192) and
    pixel noise (sigma up to 2.5 grey levels)."""
    b = rng.uniform(0.75, 1.25)
    c = rng.uniform(0.75, 1.25)
    s = rng.uniform(0.7, 1.3)
    gain = rng.uniform(0.92, 1.08, 3).astype(np.float32)
    noise_sigma = rng.uniform(0.0, 2.5 / 255.0) if camera else 0.0

    def apply(rgb_hw3: np.ndarray) -> np.ndarray:
        x = rgb_hw3.astype(np.float32) / 255.0
        if camera and rng.random() < 0.5:
            sigma = rng.uniform(0.3, 1.2) * rgb_hw3.shape[1] / 256.0
            x = cv2.GaussianBlur(x, (0, 0), sigma)
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * s
        x = (x - x.mean()) * c + x.mean()
        x = x * b * gain
        if noise_sigma:
            x = x + rng.normal(0.0, noise_sigma, x.shape).astype(np.float32)
        return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    return apply


FLIP_44 = np.diag([-1.0, 1.0, 1.0, 1.0])


def perturb_pose(rng: np.random.Generator, world_T_cam: np.ndarray, rot_deg: float, trans_m: float) -> np.ndarray:
    """`world_T_cam` moved in its camera frame by a rotation (axis-angle with per-axis standard
    deviation `rot_deg` degrees) and a translation (per-axis standard deviation `trans_m`)."""
    d = np.eye(4)
    d[:3, :3] = cv2.Rodrigues(rng.normal(0.0, np.radians(rot_deg), 3))[0]
    d[:3, 3] = rng.normal(0.0, trans_m, 3)
    return world_T_cam @ d


# truth hints (`TrainSet.truth_hint_p`): relative error (log std) of a hint pixel at confidence 0
# and at TRUTH_FULL_CONF or more, linear between
TRUTH_SIGMA_LOW_CONF, TRUTH_SIGMA_FULL_CONF, TRUTH_FULL_CONF = 0.3, 0.02, 0.5


def truth_hint(rng: np.random.Generator, gt_hw: np.ndarray, hint_d_hw: np.ndarray, hint_c_hw: np.ndarray):
    """A hint whose error follows its confidence: the ground truth times exp(e) on the pixels of
    a rendered TSDF hint, with that hint's confidences. e = sigma(conf) * (z + 0.3 z_pixel): one
    error per sample (real hints are off in scale per frame), a little per pixel; sigma falls
    from 0.3 at confidence 0 to 0.02 at 0.5. Why: hints from the network's own predictions have
    errors tied to the current frame's own error, which taught a Hint MLP fine-tune to read them
    in a way that hurt with correct hints on unseen rooms (README); these teach what confidence
    means."""
    has = (hint_d_hw > 0) & (gt_hw > 0)
    t = np.clip(hint_c_hw / TRUTH_FULL_CONF, 0.0, 1.0)
    sigma = TRUTH_SIGMA_LOW_CONF + (TRUTH_SIGMA_FULL_CONF - TRUTH_SIGMA_LOW_CONF) * t
    e = sigma * (rng.normal() + 0.3 * rng.normal(size=gt_hw.shape))
    return (np.where(has, gt_hw * np.exp(e), 0.0).astype(np.float32),
            np.where(has, hint_c_hw, 0.0).astype(np.float32))


class TrainSet(torch.utils.data.Dataset):
    """Samples of several sequences as network tensors.

    hint_mix: probabilities of (no hint, full-sequence TSDF hint, partial TSDF hint); a sample
    whose sequence has no hints of the drawn kind gets none. augment: colour jitter and random
    horizontal flips (the images, K's cx and the poses are mirrored together, so the geometry
    stays consistent); `camera_augment` adds blur and pixel noise (`_jitter`; off by default:
    the only run with it, restarted from the shipped model, got worse, see the README).
    truth_hint_p: the share of hinted samples whose hint depth is replaced by `truth_hint`
    (off by default; the paper trains on the network's own hints only).
    pose_noise: (rotation degrees, translation metres) or None; with `augment`, each source pose
    the network is given is moved by a random rotation and translation, per axis normal with
    those standard deviations times one uniform factor in [0, 1) per sample (so samples range
    from exact poses to poor ones), while the losses keep the true poses ("world_T_src_in" is
    the network's input). Why: at run time poses come from VIO, and even the 7-Scenes ground
    truth disagrees with its images on 4 of the 15 dev keyframes (`edge-app eval consistency`;
    a PnP against earlier landmarks moved two of them by 1.1 deg / 5 cm and 1.7 deg / 12 cm);
    where the poses mislead the matching, a hint is what is left to go by. Off by default.
    scale_range: (lo, hi) or None; with `augment`, each sample's world is scaled by s,
    log-uniform in [lo, hi]: depths, hint depths and camera positions times s, images unchanged.
    That is the same scene built s times larger, seen through the same images, so it is exactly
    consistent. Why: a network can read absolute depth from the rooms' look (object sizes, the
    renderer's camera heights and distances); on a scaled world only the poses (the cost volume)
    carry the scale. The generator's views have a median depth of 2.5 m (room medians 2.1-3.0 m),
    handheld captures of counters and furniture often less (ICL-NUIM living room: 1.8 m). Off by
    default: the restarts with it (2026-12-17) got worse on 7-Scenes (README).
    baseline_noise: (share, max factor) or None; with `augment`, that share of the *hinted*
    samples is given source poses whose positions relative to the current camera are all scaled
    by one factor, log-uniform in [1/max, max] (after any `pose_noise`; the losses keep the true
    poses). Such a cost volume agrees with a depth that many times the truth, and the hint, made
    with the true poses, is what says so. Why: on 4 of the 7-Scenes dev keyframes the images
    agree with a depth 1.18-1.38x the truth; on two of them (183, 193) the epipolar geometry is
    right and only the baselines' length off (README, "Source poses checked against the images"),
    and scaling each hinted prediction to the map mends them (`--map-scale`); whole-network pose
    noise taught the network to distrust matching everywhere and cost the rendered rooms.
    No-hint samples keep their poses: without a hint nothing in the sample says the scale is
    off. Off by default."""

    def __init__(self, seqs: list[TrainSequence], n_sources: int, augment: bool = True,
                 hint_mix=(1.0, 0.0, 0.0), seed: int = 0, samples: Optional[list] = None,
                 camera_augment: bool = False, truth_hint_p: float = 0.0,
                 scale_range: Optional[tuple[float, float]] = None,
                 pose_noise: Optional[tuple[float, float]] = None,
                 baseline_noise: Optional[tuple[float, float]] = None):
        if scale_range is not None and not (0 < scale_range[0] <= scale_range[1]):
            raise ValueError(f"scale_range: want 0 < lo <= hi, got {scale_range}")
        if pose_noise is not None and (len(pose_noise) != 2 or not all(np.isfinite(v) and v >= 0 for v in pose_noise)):
            raise ValueError(f"pose_noise: want (rotation degrees, translation metres) >= 0, got {pose_noise}")
        if baseline_noise is not None and (len(baseline_noise) != 2 or not 0 <= baseline_noise[0] <= 1
                                           or not (np.isfinite(baseline_noise[1]) and baseline_noise[1] >= 1)):
            raise ValueError(f"baseline_noise: want (share in [0, 1], max factor >= 1), got {baseline_noise}")
        self.baseline_noise = baseline_noise
        self.scale_range = scale_range
        self.pose_noise = pose_noise
        self.seqs = seqs
        self.S = n_sources
        self.augment = augment
        self.camera_augment = camera_augment
        self.truth_hint_p = truth_hint_p
        self.hint_mix = np.asarray(hint_mix, np.float64) / np.sum(hint_mix)
        self.seed = seed
        self.items = samples if samples is not None else [
            (si, i, src) for si, s in enumerate(seqs) for i, src in build_samples(s, n_sources)]
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> dict:
        si, i, src = self.items[k]
        seq = self.seqs[si]
        rng = np.random.default_rng([self.seed, self.epoch, k])
        frames = [i] + list(src)
        rgb = [seq.rgb[j] for j in frames]
        K = seq.K[i].astype(np.float64).copy()
        poses = seq.poses[frames].copy()
        depth = seq.depth[frames].copy()
        kind = int(rng.choice(3, p=self.hint_mix))
        if kind != HINT_NONE and kind in seq.hints:
            hd, hc = seq.hints[kind]
            hint_d, hint_c = hd[i].astype(np.float32), hc[i].astype(np.float32)
            if self.truth_hint_p and rng.random() < self.truth_hint_p:
                hint_d, hint_c = truth_hint(rng, depth[0], hint_d, hint_c)
        else:
            kind = HINT_NONE
            hint_d = np.zeros_like(depth[0])
            hint_c = np.zeros_like(depth[0])
        if self.augment:
            jit = _jitter(rng, camera=self.camera_augment)
            rgb = [jit(x) for x in rgb]
            if rng.random() < 0.5:
                W = rgb[0].shape[1]
                rgb = [x[:, ::-1] for x in rgb]
                depth = depth[:, :, ::-1]
                hint_d, hint_c = hint_d[:, ::-1], hint_c[:, ::-1]
                K[0, 2] = W - 1 - K[0, 2]
                poses = FLIP_44 @ poses @ FLIP_44
            if self.scale_range is not None:
                lo, hi = self.scale_range
                scale = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
                depth = depth * np.float32(scale)
                hint_d = hint_d * np.float32(scale)
                poses[:, :3, 3] *= scale
        Kh = scale_K(K, (rgb[0].shape[1], rgb[0].shape[0]), (depth.shape[2], depth.shape[1]))
        f32 = np.float32
        extra = {}
        if self.augment and self.pose_noise is not None:
            u = rng.uniform()
            extra["world_T_src_in"] = torch.from_numpy(np.stack(
                [perturb_pose(rng, T, u * self.pose_noise[0], u * self.pose_noise[1]) for T in poses[1:]]).astype(f32))
        if self.augment and self.baseline_noise is not None:
            # every sample carries the key, so that batches of scaled and unscaled samples collate
            given = extra["world_T_src_in"].numpy().astype(np.float64) if extra else poses[1:]
            share, top = self.baseline_noise
            if kind != HINT_NONE and rng.random() < share:
                given = scale_baselines(poses[0], given, float(np.exp(rng.uniform(-np.log(top), np.log(top)))))
            extra["world_T_src_in"] = torch.from_numpy(given.astype(f32))
        return {**extra, "cur_rgb": torch.from_numpy(normalise_rgb(rgb[0])),
                "src_rgb": torch.from_numpy(np.stack([normalise_rgb(x) for x in rgb[1:]])),
                "K": torch.from_numpy(K.astype(f32)), "K_out": torch.from_numpy(Kh.astype(f32)),
                "world_T_cur": torch.from_numpy(poses[0].astype(f32)),
                "world_T_src": torch.from_numpy(poses[1:].astype(f32)),
                "gt": torch.from_numpy(np.ascontiguousarray(depth[0:1])),
                "src_gt": torch.from_numpy(np.ascontiguousarray(depth[1:, None])),
                "hint_depth": torch.from_numpy(np.ascontiguousarray(hint_d[None])),
                "hint_conf": torch.from_numpy(np.ascontiguousarray(hint_c[None])),
                "hint_kind": kind}
