"""The shipped DoubleTake depth model, run with onnxruntime alone (no torch at run time).

A model folder holds `manifest.json` and, per precision (`fp32`, `int8`), two graphs:
`encoder` (rgb -> matching features, once per keyframe, cached by the caller) and `predict`
(current image and features, cached source features, plane-sweep geometry, hint -> log depth).
Every file's sha256 is checked against the manifest before it is loaded; a mismatch is refused.

Units: metres; poses `world_T_cam` 4x4 (OpenCV axes); K in pixels of the image it belongs to.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np

from .frame import scale_K

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "edge-app-model"
MANIFEST_VERSION = 1
PRECISIONS = ("fp32", "int8")
DEFAULT_MODEL_DIR = Path(__file__).resolve().parent.parent / "models" / "edge"


class ModelError(ValueError):
    """A model folder that cannot be used: missing or mismatching files, bad manifest."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(model_dir) -> dict:
    p = Path(model_dir) / MANIFEST
    if not p.is_file():
        raise ModelError(f"{model_dir}: no {MANIFEST} (not a model folder)")
    try:
        m = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ModelError(f"{p}: not valid JSON ({e})") from None
    if m.get("format") != MANIFEST_FORMAT or m.get("version") != MANIFEST_VERSION:
        raise ModelError(f"{p}: format {m.get('format')!r} version {m.get('version')!r}, "
                         f"expected {MANIFEST_FORMAT!r} version {MANIFEST_VERSION}")
    for key in ("config", "input", "files"):
        if key not in m:
            raise ModelError(f"{p}: missing key {key!r}")
    return m


def verified_path(model_dir, entry: dict) -> Path:
    """The file of a manifest entry after checking that it exists and its sha256 matches."""
    path = Path(model_dir) / entry["path"]
    if not path.is_file():
        raise ModelError(f"{path}: missing (listed in the manifest)")
    got = sha256_file(path)
    if got != entry["sha256"]:
        raise ModelError(f"{path}: sha256 {got[:16]}… does not match the manifest's {entry['sha256'][:16]}…; "
                         "the file is corrupt or was replaced, refusing to load it")
    return path


def sweep_inputs(K_33: np.ndarray, world_T_cur: np.ndarray, world_T_src: Sequence[np.ndarray],
                 image_wh: tuple[int, int]) -> dict:
    """The host-side plane-sweep tensors of the predict graph (batch 1, float32); K_33 is for
    the input image of `image_wh`, the sweep runs at 1/4 of it."""
    W, H = image_wh
    K_cv = scale_K(K_33, (W, H), (W // 4, H // 4))
    T_src = np.stack([np.asarray(T, np.float64) for T in world_T_src])       # S,4,4
    src_T_cur = np.linalg.inv(T_src) @ np.asarray(world_T_cur, np.float64)[None]
    f = np.float32
    return {"K_cv": K_cv[None].astype(f), "invK_cv": np.linalg.inv(K_cv)[None].astype(f),
            "src_T_cur": src_T_cur[None].astype(f), "world_R_cur": np.asarray(world_T_cur)[None, :3, :3].astype(f),
            "world_R_src": T_src[None, :, :3, :3].astype(f)}


@dataclass
class Prepared:
    """A frame at the model's input size: normalised image (1,3,H,W) and K for it."""
    rgb_13hw: np.ndarray
    K_33: np.ndarray


class DepthModel:
    """Encoder + predict sessions of one precision of a model folder."""

    def __init__(self, model_dir=DEFAULT_MODEL_DIR, precision: str = "int8", threads: int = 2,
                 spinning: bool = False):
        """`spinning`: let onnxruntime's idle worker threads spin-wait for the next run (its
        default). Off here: each session has its own pool, and on 2 cores the spinning threads
        of one session took the cores from the other session, from Open3D's hint render and
        fusion and from the landmark thread. With it off the pipeline took 0.60-0.86x the time
        per keyframe (`bench pipeline`, which measures both in the same run; 2 cores, README)."""
        import onnxruntime as ort

        if precision not in PRECISIONS:
            raise ModelError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.dir = Path(model_dir)
        self.manifest = load_manifest(self.dir)
        files = self.manifest["files"].get(precision)
        if not files:
            raise ModelError(f"{self.dir}: the manifest lists no {precision} files")
        cfg = self.manifest["config"]
        self.precision = precision
        self.image_wh = tuple(cfg["image_wh"])
        self.output_wh = (self.image_wh[0] // 2, self.image_wh[1] // 2)
        self.sources = int(cfg["sources"])
        self.mean = np.float32(self.manifest["input"]["rgb_mean"])
        self.std = np.float32(self.manifest["input"]["rgb_std"])
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.encoder = ort.InferenceSession(str(verified_path(self.dir, files["encoder"])), so,
                                            providers=["CPUExecutionProvider"])
        self.predictor = ort.InferenceSession(str(verified_path(self.dir, files["predict"])), so,
                                              providers=["CPUExecutionProvider"])
        self._names = [i.name for i in self.predictor.get_inputs()]

    @property
    def model_id(self) -> str:
        """Name and the predict graph's sha256 prefix: recorded in maps built from this model."""
        e = self.manifest["files"][self.precision]["predict"]
        return f"{self.manifest['name']}-{self.precision}-{e['sha256'][:12]}"

    def prepare(self, rgb_hw3: np.ndarray, K_33: np.ndarray) -> Prepared:
        """Resize (area) to the input size, normalise; K follows the image."""
        h, w = rgb_hw3.shape[:2]
        if rgb_hw3.ndim != 3 or rgb_hw3.shape[2] != 3 or rgb_hw3.dtype != np.uint8:
            raise ValueError(f"rgb must be HxWx3 uint8, got {rgb_hw3.shape} {rgb_hw3.dtype}")
        W, H = self.image_wh
        img = rgb_hw3 if (w, h) == (W, H) else cv2.resize(rgb_hw3, (W, H), interpolation=cv2.INTER_AREA)
        x = (img.astype(np.float32) * np.float32(1 / 255.0) - self.mean) / self.std
        return Prepared(np.ascontiguousarray(x.transpose(2, 0, 1)[None]), scale_K(K_33, (w, h), (W, H)))

    def encode(self, p: Prepared) -> np.ndarray:
        """Matching features (C, H/4, W/4) of a prepared frame."""
        return self.encoder.run(None, {"rgb": p.rgb_13hw})[0][0]

    def output_K(self, p: Prepared) -> np.ndarray:
        return scale_K(p.K_33, self.image_wh, self.output_wh)

    def predict(self, cur: Prepared, cur_feats_chw: np.ndarray, src_feats: Sequence[np.ndarray],
                world_T_cur: np.ndarray, world_T_src: Sequence[np.ndarray],
                hint_depth_hw: Optional[np.ndarray] = None, hint_conf_hw: Optional[np.ndarray] = None) -> np.ndarray:
        """Depth (float32 metres) at the output size (K = `output_K(cur)`). Exactly
        `self.sources` sources; hint depth (0 = none) and confidence at the output size."""
        feeds = self.predict_feeds(cur, cur_feats_chw, src_feats, world_T_cur, world_T_src,
                                   hint_depth_hw, hint_conf_hw)
        log_depth = self.predictor.run(None, feeds)[0]
        return np.exp(log_depth[0, 0]).astype(np.float32)

    def predict_feeds(self, cur: Prepared, cur_feats_chw: np.ndarray, src_feats: Sequence[np.ndarray],
                      world_T_cur: np.ndarray, world_T_src: Sequence[np.ndarray],
                      hint_depth_hw: Optional[np.ndarray] = None,
                      hint_conf_hw: Optional[np.ndarray] = None) -> dict[str, np.ndarray]:
        """The predict graph's inputs for `predict` (checked), for tools that run the graph
        themselves (e.g. with an intermediate tensor as an extra output)."""
        if len(src_feats) != self.sources or len(world_T_src) != self.sources:
            raise ValueError(f"the model takes {self.sources} sources, got {len(src_feats)} features "
                             f"and {len(world_T_src)} poses")
        w, h = self.output_wh
        if hint_depth_hw is None:
            hint_depth_hw = np.zeros((h, w), np.float32)
            hint_conf_hw = np.zeros((h, w), np.float32)
        for name, a in (("hint depth", hint_depth_hw), ("hint confidence", hint_conf_hw)):
            if a is None or a.shape != (h, w):
                raise ValueError(f"{name} must be {h}x{w} (the output size), got "
                                 f"{None if a is None else a.shape}")
        feeds = {"cur_rgb": cur.rgb_13hw, "cur_feats": cur_feats_chw[None].astype(np.float32, copy=False),
                 "src_feats": np.stack(src_feats)[None].astype(np.float32, copy=False),
                 **sweep_inputs(cur.K_33, world_T_cur, world_T_src, self.image_wh),
                 "hint_depth": np.nan_to_num(hint_depth_hw).astype(np.float32)[None, None],
                 "hint_conf": np.nan_to_num(hint_conf_hw).astype(np.float32)[None, None]}
        return {k: feeds[k] for k in self._names}
