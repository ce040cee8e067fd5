"""The DoubleTake network in torch (training only; the runtime uses the exported ONNX graphs).

Structure (DESIGN.md §3): a matching encoder shared by the current and the source frames, an
image-encoder pyramid of the current frame, a plane-sweep feature volume with per-(pixel, plane)
metadata reduced by the matching MLP, the Hint MLP on [score, |hint - plane|, confidence], and a
2D U-Net over the cost volume (planes as channels) with multi-scale log-depth outputs.

Units: metres; poses `world_T_cam` 4x4 (OpenCV axes); K in pixels of the *input* image.
Encoders are plain conv stacks trained from scratch (no pretrained weights exist here); the
`paper` config keeps the paper's sizes, `edge` is the CPU one (sizes chosen from
`models.bench_warp`: 4 sources x 32 planes at 1/4 of 256x192 warp in about 23 ms).
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass(frozen=True)
class NetConfig:
    name: str
    image_wh: tuple[int, int]          # input size (W, H)
    sources: int
    planes: int
    min_depth_m: float = 0.25
    max_depth_m: float = 5.0
    feat_channels: int = 16            # matching features
    stem_channels: int = 64
    match_hidden: int = 128            # matching MLP hidden width
    hint_hidden: int = 12
    pyramid: tuple[int, ...] = (24, 48, 64, 160, 256)   # image encoder, strides 2..32
    cv_channels: tuple[int, ...] = (64, 128, 256, 384)  # cost-volume encoder, strides 4..32
    dec_channels: tuple[int, ...] = (256, 128, 64, 64)  # decoder, strides 16..2

    @property
    def metadata_dim(self) -> int:
        """Per (pixel, plane): S+1 feature vectors, per source validity, depth, dot, ray cosine,
        ray direction and 3 pose distances; the plane depth; the current ray direction."""
        s, c = self.sources, self.feat_channels
        return c * (s + 1) + s * (1 + 1 + 1 + 1 + 3 + 3) + 1 + 3


CONFIGS = {
    "paper": NetConfig("paper", (512, 384), sources=7, planes=64),
    "edge": NetConfig("edge", (256, 192), sources=4, planes=32, stem_channels=32, match_hidden=32,
                      pyramid=(16, 24, 40, 80, 128), cv_channels=(48, 64, 96, 128),
                      dec_channels=(96, 64, 48, 32)),
}
assert CONFIGS["paper"].metadata_dim == 202


_EXPORT_LAYOUT = False


@contextlib.contextmanager
def export_layout():
    """Run the per-(plane, pixel) MLPs as ONNX export does (Conv3d, `W @ x`) in torch too: the
    baseline of `models.bench_train` and of the parity test."""
    global _EXPORT_LAYOUT
    before, _EXPORT_LAYOUT = _EXPORT_LAYOUT, True
    try:
        yield
    finally:
        _EXPORT_LAYOUT = before


def _gemm_layout() -> bool:
    return not (_EXPORT_LAYOUT or torch.onnx.is_in_onnx_export())


def _full_precision(device_type: str):
    """Autocast off (`models.train --autocast bf16`): the sweep geometry (pixel coordinates up to
    64, pose products) and the log-depth heads stay fp32, where bf16's 8-bit mantissa rounds a
    coordinate by up to 0.125 px and the log depth by up to 0.006 (0.6 %). A no-op without autocast."""
    return torch.autocast(device_type, enabled=False)


def _f32(x):
    """x as fp32; no Cast node in an exported graph, where x is fp32 already."""
    return x if x.dtype == torch.float32 else x.float()


def _gemm(W, x):
    """W (k, m) applied to x (B, m, n): one batched GEMM per sample. `W @ x` folds the batch into
    one matrix product by transposing x, a copy of the whole cost volume each way (the copies
    were 15 % of a CPU training step). ONNX export keeps `W @ x`: a MatMul, as shipped."""
    if not _gemm_layout():
        return W @ x
    return torch.bmm(W.expand(x.shape[0], *W.shape), x)


class PointwiseMLP(nn.Sequential):
    """1x1x1 Conv3d layers and activations applied at every (plane, pixel) of a (B, c, D, h, w)
    volume. Trained as batched GEMMs over (B, c, D·h·w), the same numbers: torch's CPU Conv3d
    with a 1x1x1 kernel and 12-32 channels, with its backward, was a fifth of a training step.
    ONNX export keeps the Conv3d nodes (the shipped graphs' structure, which `models.recover` and
    `models.hint_response` read; onnxruntime runs them as fast as MatMuls)."""

    def forward(self, x):
        if not _gemm_layout():
            return super().forward(x)
        B, sp = x.shape[0], x.shape[2:]
        y = x.reshape(B, x.shape[1], -1)
        for m in self:
            if isinstance(m, nn.Conv3d):
                W = m.weight.reshape(m.out_channels, -1)
                y = torch.baddbmm(m.bias[None, :, None], W.expand(B, *W.shape), y)
            else:
                y = m(y)
        return y.reshape(B, y.shape[1], *sp)


def conv(cin, cout, k=3, s=1):
    return nn.Conv2d(cin, cout, k, s, k // 2)


class BasicBlock(nn.Module):
    """ResNet basic block; `norm=False` for the cost-volume U-Net (no normalisation there)."""

    def __init__(self, cin, cout, stride=1, norm=True):
        super().__init__()
        Norm = nn.BatchNorm2d if norm else nn.Identity
        self.c1, self.n1 = conv(cin, cout, 3, stride), Norm(cout)
        self.c2, self.n2 = conv(cout, cout), Norm(cout)
        self.skip = None if (cin == cout and stride == 1) else nn.Sequential(conv(cin, cout, 1, stride), Norm(cout))

    def forward(self, x):
        y = F.relu(self.n1(self.c1(x)))
        y = self.n2(self.c2(y))
        return F.relu(y + (x if self.skip is None else self.skip(x)))


class MatchingEncoder(nn.Module):
    """ResNet-18 stem + first stage (stride 4), 1x1 to 128, IN, LeakyReLU, 3x3 to C, IN."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        c = cfg.stem_channels
        self.stem = nn.Sequential(nn.Conv2d(3, c, 7, 2, 3), nn.BatchNorm2d(c), nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        self.stage = nn.Sequential(BasicBlock(c, c), BasicBlock(c, c))
        self.head = nn.Sequential(nn.Conv2d(c, 128, 1), nn.InstanceNorm2d(128), nn.LeakyReLU(0.2),
                                  conv(128, cfg.feat_channels), nn.InstanceNorm2d(cfg.feat_channels))

    def forward(self, rgb):
        return self.head(self.stage(self.stem(rgb)))


class ImageEncoder(nn.Module):
    """Feature pyramid of the current frame at strides 2, 4, 8, 16, 32."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        chans = (3,) + tuple(cfg.pyramid)
        self.stages = nn.ModuleList(BasicBlock(chans[i], chans[i + 1], stride=2) for i in range(5))

    def forward(self, rgb):
        feats, x = [], rgb
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


def plane_depths(cfg: NetConfig) -> torch.Tensor:
    return torch.exp(torch.linspace(math.log(cfg.min_depth_m), math.log(cfg.max_depth_m), cfg.planes))


def sweep_geometry(K_cv, world_T_cur, world_T_src) -> dict:
    """What the plane sweep needs from K (at the cost-volume size, B,3,3) and the poses
    (B,4,4), (B,S,4,4): computed on the host at run time (matrix inverses do not export to
    ONNX), in torch during training."""
    return {"K_cv": K_cv, "invK_cv": torch.linalg.inv(K_cv),
            "src_T_cur": torch.linalg.inv(world_T_src) @ world_T_cur[:, None],
            "world_R_cur": world_T_cur[:, :3, :3], "world_R_src": world_T_src[..., :3, :3]}


def _unit(x, dim: int):
    """x / |x| along a 3-vector axis; explicit because torch's norm over a strided middle axis
    was 70 ms of the 117 ms feature volume (edge config, 2 threads)."""
    a, b, c = x.unbind(dim)
    return x / torch.sqrt(a * a + b * b + c * c).clamp(min=1e-12).unsqueeze(dim)


def _sweep_parts(cfg: NetConfig, cur_f, src_f, K_cv, invK_cv, src_T_cur, world_R_cur, world_R_src) -> dict:
    """The metadata of the plane sweep, grouped by what they vary over (so the matching MLP's
    first layer can be applied without building the full volume):
    warped (B,S,C,D,hw), scalars [validity, source depth, dot, ray cosine] (B,S,4,D,hw),
    ray_src (B,S,3,D,hw) world-frame unit rays, pose (B,S,3) [combined, rotation, translation],
    depths (D,), ray_cur (B,3,hw)."""
    B, C, h, w = cur_f.shape
    S, D = src_f.shape[1], cfg.planes
    dev, dt = cur_f.device, cur_f.dtype
    depths = plane_depths(cfg).to(dev, dt)                                     # D
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=dt), torch.arange(w, device=dev, dtype=dt), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], 0).reshape(3, -1)            # 3, hw
    rays = invK_cv @ pix                                                      # B,3,hw (z = 1)
    ray_dir = _unit(rays, 1)
    # a point at plane depth d on a ray is d * ray, so in the source camera it is
    # d * (R ray) + t: rotate the rays once per source instead of once per plane
    R, t = src_T_cur[..., :3, :3], src_T_cur[..., :3, 3:]                     # B,S,3,3 / B,S,3,1
    Rr = R @ rays[:, None]                                                     # B,S,3,hw
    dd = depths[None, None, :, None, None]
    p_src = dd * Rr[:, :, None] + t[:, :, None]                                # B,S,D,3,hw
    x, y, z = p_src.unbind(3)                                                  # B,S,D,hw
    valid = (z > 1e-3).to(dt)
    zi = 1.0 / z.clamp(min=1e-3)
    Kb = K_cv[:, None, None]                                                   # B,1,1,3,3
    u = (Kb[..., 0, 0, None] * x + Kb[..., 0, 1, None] * y) * zi + Kb[..., 0, 2, None]
    v = Kb[..., 1, 1, None] * y * zi + Kb[..., 1, 2, None]
    # align_corners=False: onnxruntime's GridSample has a fast path only for it (5-10x faster
    # than align_corners=True here, models/bench_warp.py); pixel centres are at (u + 0.5) / w
    grid = torch.stack([(u + 0.5) / w * 2 - 1, (v + 0.5) / h * 2 - 1], -1)     # B,S,D,hw,2
    inside = ((grid.abs() <= 1).all(-1)).to(dt)
    warped = F.grid_sample(src_f.reshape(B * S, C, h, w), grid.reshape(B * S, D * h, w, 2),
                           mode="bilinear", padding_mode="zeros", align_corners=False)
    warped = warped.reshape(B, S, C, D, h * w)
    dot = (warped * cur_f.reshape(B, 1, C, 1, h * w)).sum(2) / C               # B,S,D,hw
    # world-frame unit ray to the point from each source: world_R_src (d R ray + t) / |p_src|
    A = world_R_src @ Rr                                                       # B,S,3,hw
    bw = world_R_src @ t                                                       # B,S,3,1
    inv_norm = 1.0 / torch.sqrt(x * x + y * y + z * z).clamp(min=1e-12)        # B,S,D,hw
    ray_src_world = (dd * A[:, :, None] + bw[:, :, None]) * inv_norm[:, :, :, None]  # B,S,D,3,hw
    ray_cur_world = world_R_cur @ ray_dir                                      # B,3,hw
    cos = (ray_src_world * ray_cur_world[:, None, None]).sum(3)               # B,S,D,hw
    rel = src_T_cur
    r = torch.sqrt((2 * (1 - torch.clamp(rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2], max=3) / 3)).clamp(min=0))
    tr = rel[..., :3, 3].norm(dim=-1)
    pose = torch.stack([torch.sqrt(tr ** 2 + r ** 2), r, tr], 2)              # B,S,3
    return {"warped": warped, "scalars": torch.stack([valid * inside, z, dot, cos], 2),
            "ray_src": ray_src_world.transpose(2, 3), "pose": pose, "depths": depths, "ray_cur": ray_cur_world}


def feature_volume(cfg: NetConfig, cur_f, src_f, K_cv, invK_cv, src_T_cur, world_R_cur, world_R_src):
    """The full metadata volume (B, M, D, h, w), channel order: current features, plane depth,
    current ray; then per source: warped features, validity, depth, dot, cosine, ray, pose.
    Kept as the reference definition; the network uses `match_scores`, which gives the same
    result without building this (large) tensor."""
    B, C, h, w = cur_f.shape
    S, D = src_f.shape[1], cfg.planes
    q = _sweep_parts(cfg, cur_f, src_f, K_cv, invK_cv, src_T_cur, world_R_cur, world_R_src)
    per_src = torch.cat([q["warped"], q["scalars"], q["ray_src"],
                         q["pose"][..., None, None].expand(B, S, 3, D, h * w)], 2).reshape(B, -1, D, h, w)
    common = torch.cat([
        cur_f[:, :, None].expand(B, C, D, h, w),
        q["depths"][None, None, :, None, None].expand(B, 1, D, h, w),
        q["ray_cur"].reshape(B, 3, 1, h, w).expand(B, 3, D, h, w)], 1)
    return torch.cat([common, per_src], 1)


def match_scores(cfg: NetConfig, mlp: nn.Sequential, cur_f, src_f, geom: dict):
    """`mlp(feature_volume(...))` (B,1,D,h,w) with the first (linear) layer split by input
    group: terms constant over planes or pixels are computed once and broadcast, and the
    202-channel volume is never concatenated (that concat was most of the edge model's time)."""
    B, C, h, w = cur_f.shape
    S, D, n = src_f.shape[1], cfg.planes, h * w
    with _full_precision(cur_f.device.type):
        q = _sweep_parts(cfg, _f32(cur_f), _f32(src_f), geom["K_cv"], geom["invK_cv"], geom["src_T_cur"],
                         geom["world_R_cur"], geom["world_R_src"])
    W = mlp[0].weight.reshape(mlp[0].out_channels, -1)                        # k, M
    k = W.shape[0]
    Wc, Ws = W[:, :C + 4], W[:, C + 4:].reshape(k, S, C + 10)
    common = (_gemm(Wc[:, :C], cur_f.reshape(B, C, n)) + _gemm(Wc[:, C + 1:], q["ray_cur"])
              + mlp[0].bias[None, :, None])                                   # B,k,n
    Wf = Ws[:, :, :C].reshape(k, S * C)
    Wsc = Ws[:, :, C:C + 4].reshape(k, S * 4)
    Wr = Ws[:, :, C + 4:C + 7].reshape(k, S * 3)
    Wp = Ws[:, :, C + 7:].reshape(k, S * 3)
    hid = (_gemm(Wf, q["warped"].reshape(B, S * C, D * n)) + _gemm(Wsc, q["scalars"].reshape(B, S * 4, D * n))
           + _gemm(Wr, q["ray_src"].reshape(B, S * 3, D * n))).reshape(B, k, D, n)
    hid = (hid + common[:, :, None] + (Wc[:, C:C + 1] * q["depths"][None])[None, :, :, None]
           + (Wp @ q["pose"].reshape(B, S * 3, 1))[:, :, :, None])
    return mlp[1:](hid.reshape(B, k, D, h, w))


def cost_volume_K(K):
    """K (B,3,3) of the input image rescaled to the 1/4 cost-volume size (pixel centres)."""
    K_cv = K.clone()
    K_cv[:, :2] = K[:, :2] / 4
    K_cv[:, :2, 2] = (K[:, :2, 2] + 0.5) / 4 - 0.5
    return K_cv


class DoubleTake(nn.Module):
    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.matching = MatchingEncoder(cfg)
        self.image = ImageEncoder(cfg)
        m = cfg.metadata_dim
        self.match_mlp = PointwiseMLP(nn.Conv3d(m, cfg.match_hidden, 1), nn.LeakyReLU(0.2),
                                      nn.Conv3d(cfg.match_hidden, cfg.match_hidden, 1), nn.LeakyReLU(0.2),
                                      nn.Conv3d(cfg.match_hidden, 1, 1))
        hh = cfg.hint_hidden
        self.hint_mlp = PointwiseMLP(nn.Conv3d(3, hh, 1), nn.LeakyReLU(0.2), nn.Conv3d(hh, hh, 1),
                                     nn.LeakyReLU(0.2), nn.Conv3d(hh, 1, 1))
        cv, py, dec = cfg.cv_channels, cfg.pyramid, cfg.dec_channels
        # cost-volume encoder: stride 4 (planes as channels + image features), then three
        # stride-2 stages, each fused with the image features of its stride
        self.cv_in = BasicBlock(cfg.planes + py[1], cv[0], norm=False)
        self.cv_down = nn.ModuleList(BasicBlock(cv[i - 1], cv[i], stride=2, norm=False) for i in range(1, 4))
        self.cv_fuse = nn.ModuleList(BasicBlock(cv[i] + py[i + 1], cv[i], norm=False) for i in range(1, 4))
        skips = (cv[2], cv[1], cv[0], py[0])            # strides 16, 8, 4, 2
        prev = (cv[3],) + tuple(dec[:3])
        self.dec = nn.ModuleList(BasicBlock(prev[i] + skips[i], dec[i], norm=False) for i in range(4))
        self.heads = nn.ModuleList(conv(dec[i], 1) for i in range(4))

    def encode(self, rgb):
        """Matching features of one image batch (B,3,H,W) -> (B,C,H/4,W/4): cached per keyframe."""
        return self.matching(rgb)

    def forward(self, cur_rgb, src_rgb, K, world_T_cur, world_T_src, hint_depth=None, hint_conf=None):
        """cur_rgb (B,3,H,W) normalised, src_rgb (B,S,3,H,W), K (B,3,3) for the input size,
        poses (B,4,4) / (B,S,4,4), hint depth and confidence (B,1,H/2,W/2) or None.
        Returns log depths at strides 16, 8, 4, 2 (B,1,h,w each), finest last."""
        B, S = src_rgb.shape[:2]
        cur_f = self.encode(cur_rgb)
        src_f = self.encode(src_rgb.flatten(0, 1)).reshape(B, S, *cur_f.shape[1:])
        with _full_precision(K.device.type):
            geom = sweep_geometry(cost_volume_K(_f32(K)), _f32(world_T_cur), _f32(world_T_src))
        return self.predict(cur_rgb, cur_f, src_f, geom, hint_depth, hint_conf)

    def predict(self, cur_rgb, cur_f, src_f, geom: dict, hint_depth=None, hint_conf=None):
        """Everything after the matching encoder: the per-keyframe graph at run time, fed with
        cached source features and host-computed `sweep_geometry`."""
        cfg = self.cfg
        B = cur_rgb.shape[0]
        score = match_scores(cfg, self.match_mlp, cur_f, src_f, geom)          # B,1,D,h,w
        D, h, w = score.shape[2:]
        if hint_depth is None:
            hint_depth = torch.zeros(B, 1, 2 * h, 2 * w, device=score.device)
            hint_conf = torch.zeros_like(hint_depth)
        hd = F.interpolate(hint_depth, size=(h, w), mode="nearest")
        hc = F.interpolate(hint_conf, size=(h, w), mode="nearest")
        has = (hd > 0).to(hd.dtype)         # hint terms in the hint's fp32, also under autocast
        planes = plane_depths(cfg).to(hd)[None, None, :, None, None]
        diff = has[:, :, None] * (hd[:, :, None] - planes).abs() + (1 - has[:, :, None]) * -1.0
        conf = has[:, :, None] * hc[:, :, None]
        cost = self.hint_mlp(torch.cat([score, diff.expand_as(score), conf.expand_as(score)], 1))[:, 0]
        img = self.image(cur_rgb)                                              # strides 2..32
        x = self.cv_in(torch.cat([cost, img[1]], 1))
        enc = [x]
        for down, fuse, feat in zip(self.cv_down, self.cv_fuse, img[2:]):
            x = down(x)
            x = fuse(torch.cat([x, F.interpolate(feat, size=x.shape[-2:], mode="nearest")], 1))
            enc.append(x)
        skips = [enc[2], enc[1], enc[0], img[0]]
        lo, hi = math.log(cfg.min_depth_m), math.log(cfg.max_depth_m)
        outs = []
        for i in range(4):
            x = F.interpolate(x, size=skips[i].shape[-2:], mode="nearest")
            x = self.dec[i](torch.cat([x, skips[i]], 1))
            with _full_precision(x.device.type):
                outs.append(lo + (hi - lo) * torch.sigmoid(self.heads[i](_f32(x))))
        return outs
