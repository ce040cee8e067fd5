"""Scale a hinted prediction to the map it was hinted from (an addition to DoubleTake's method).

A multi-view prediction takes its scale from the source poses: where they disagree with the
images (on the 7-Scenes dev frames 4 of 15 keyframes, whose predictions come out 1.10-1.44x too
far while their shape is as good as the others': Abs Rel .094-.168 after a per-frame median
scale), the whole depth map is off by one factor. The hint is a render of the TSDF fused from many
earlier predictions, so its scale is an average over many keyframes' poses. `scale_to_map`
multiplies the prediction by the median of hint / prediction over the pixels that have a hint, so
one keyframe's bad baseline does not reach its output. The Hint MLP could learn this, but the
shipped one barely reads a hint's depth (README, "Does the model read its hints?").

The map the session builds and hints from takes the prediction unscaled
(`pipeline.DepthPipeline._to_fuse`): fused scaled, each prediction is pulled to the map, which
then locks to its first keyframes' scale (ICL-NUIM: the map at 0.93-0.96x the truth against the
model's own 0.95-1.01, incremental Abs Rel .0823 -> .0927). A revisit's stored map takes it
scaled: unscaled, it would disagree with the map and wear it away. So does offline pass 2's map,
which gives no hints.

Not in the paper, so off by default: `edge-app run --map-scale` (and `eval model`, `bench
pipeline`) turns it on. It needs no ground truth and runs in well under a millisecond at 128x96.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class MapScaleConfig:
    """`min_coverage`: the fraction of output pixels that must have a hint (and a valid
    prediction) for the scale to be estimated at all; `max_factor`: the factor is clipped to
    [1 / max_factor, max_factor] (a hint cannot move a prediction by more)."""
    min_coverage: float = 0.10
    max_factor: float = 1.6

    def __post_init__(self):
        if not 0.0 < self.min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be in (0, 1], got {self.min_coverage}")
        if not self.max_factor >= 1.0:
            raise ValueError(f"max_factor must be >= 1, got {self.max_factor}")


def map_scale_factor(depth_hw: np.ndarray, hint_depth_hw: np.ndarray,
                     cfg: MapScaleConfig = MapScaleConfig()) -> Optional[float]:
    """Median hint / prediction over the pixels where both are valid (> 0, finite; metres, same
    size), clipped to the config's range; None where fewer than `min_coverage` pixels have both."""
    depth_hw = np.asarray(depth_hw)
    hint_depth_hw = np.asarray(hint_depth_hw)
    if depth_hw.shape != hint_depth_hw.shape or depth_hw.ndim != 2:
        raise ValueError(f"prediction {depth_hw.shape} and hint {hint_depth_hw.shape} must be 2-D "
                         "arrays of the same size")
    with np.errstate(invalid="ignore"):
        both = (depth_hw > 0) & (hint_depth_hw > 0) & np.isfinite(depth_hw) & np.isfinite(hint_depth_hw)
    n = int(np.count_nonzero(both))
    if n < cfg.min_coverage * both.size:          # min_coverage > 0: no pixel is too few
        return None
    log_ratio = np.log(hint_depth_hw[both].astype(np.float64)) - np.log(depth_hw[both].astype(np.float64))
    f = float(np.exp(np.median(log_ratio)))
    return min(max(f, 1.0 / cfg.max_factor), cfg.max_factor)


def scale_to_map(depth_hw: np.ndarray, hint_depth_hw: Optional[np.ndarray],
                 cfg: MapScaleConfig = MapScaleConfig()) -> tuple[np.ndarray, Optional[float]]:
    """(`depth_hw` times the map's scale factor as float32, the factor), or (`depth_hw`, None)
    where there is no hint or too little of one."""
    if hint_depth_hw is None:
        return depth_hw, None
    f = map_scale_factor(depth_hw, hint_depth_hw, cfg)
    if f is None:
        return depth_hw, None
    return (np.asarray(depth_hw, np.float32) * np.float32(f)), f
