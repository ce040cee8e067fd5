"""ONNX export of a DoubleTake network as two fixed-size graphs (issue 4, fp32 so far):

- `encoder.onnx`: rgb (1,3,H,W) -> matching features (1,C,H/4,W/4), run once per keyframe and
  cached for its later use as a source;
- `predict.onnx`: the current rgb and features, the cached source features and the host-side
  `sweep_geometry` tensors, the hint depth and confidence -> log depth (1,1,H/2,W/2).
"""
from __future__ import annotations

import copy
from pathlib import Path

import torch
import torch.nn as nn

from .network import DoubleTake

PREDICT_INPUTS = ["cur_rgb", "cur_feats", "src_feats", "K_cv", "invK_cv", "src_T_cur", "world_R_cur",
                  "world_R_src", "hint_depth", "hint_conf"]


class _Predict(nn.Module):
    def __init__(self, net: DoubleTake):
        super().__init__()
        self.net = net

    def forward(self, cur_rgb, cur_feats, src_feats, K_cv, invK_cv, src_T_cur, world_R_cur, world_R_src,
                hint_depth, hint_conf):
        geom = {"K_cv": K_cv, "invK_cv": invK_cv, "src_T_cur": src_T_cur, "world_R_cur": world_R_cur,
                "world_R_src": world_R_src}
        return self.net.predict(cur_rgb, cur_feats, src_feats, geom, hint_depth, hint_conf)[-1]


def example_inputs(net: DoubleTake) -> dict:
    """Inputs of the right shapes and plausible values (for tracing and parity checks)."""
    cfg = net.cfg
    W, H = cfg.image_wh
    S, C = cfg.sources, cfg.feat_channels
    g = torch.Generator().manual_seed(0)
    K_cv = torch.tensor([[0.2 * W, 0, W / 8 - 0.5], [0, 0.2 * W, H / 8 - 0.5], [0, 0, 1.0]])[None]
    world_T_src = torch.eye(4).repeat(1, S, 1, 1)
    world_T_src[0, :, 0, 3] = torch.linspace(-0.2, 0.2, S)
    src_T_cur = torch.linalg.inv(world_T_src)
    return {"cur_rgb": torch.randn(1, 3, H, W, generator=g),
            "cur_feats": torch.randn(1, C, H // 4, W // 4, generator=g),
            "src_feats": torch.randn(1, S, C, H // 4, W // 4, generator=g),
            "K_cv": K_cv, "invK_cv": torch.linalg.inv(K_cv), "src_T_cur": src_T_cur,
            "world_R_cur": torch.eye(3)[None], "world_R_src": world_T_src[..., :3, :3],
            "hint_depth": torch.rand(1, 1, H // 2, W // 2, generator=g) * 3,
            "hint_conf": torch.rand(1, 1, H // 2, W // 2, generator=g)}


def export(net: DoubleTake, out_dir, opset: int = 17) -> dict[str, Path]:
    """Write encoder.onnx and predict.onnx for `net` (eval mode, fixed sizes) into `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # export from a copy: exporting was seen to change what the traced torch modules compute
    # afterwards (parity against the caller's network broke by up to 6.6 in feature values)
    net = copy.deepcopy(net).eval()
    W, H = net.cfg.image_wh
    paths = {"encoder": out / "encoder.onnx", "predict": out / "predict.onnx"}
    with torch.no_grad():
        torch.onnx.export(net.matching, (torch.zeros(1, 3, H, W),), str(paths["encoder"]), opset_version=opset,
                          input_names=["rgb"], output_names=["feats"], dynamo=False)
        ex = example_inputs(net)
        torch.onnx.export(_Predict(net), tuple(ex[k] for k in PREDICT_INPUTS), str(paths["predict"]),
                          opset_version=opset, input_names=PREDICT_INPUTS, output_names=["log_depth"],
                          dynamo=False)
    return paths
