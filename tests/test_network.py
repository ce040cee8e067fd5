"""The torch DoubleTake network (training side): shapes, the plane-sweep geometry, hint coding."""
import contextlib

import pytest

torch = pytest.importorskip("torch", reason="torch is the `train` extra; `make test` installs it")

from models.network import (CONFIGS, DoubleTake, cost_volume_K, export_layout, feature_volume,  # noqa: E402
                            match_scores, plane_depths, sweep_geometry)


def test_paper_metadata_is_202_values_and_edge_is_smaller():
    assert CONFIGS["paper"].metadata_dim == 202
    assert CONFIGS["edge"].metadata_dim < 202 and CONFIGS["edge"].sources == 4
    d = plane_depths(CONFIGS["paper"])
    assert d[0].item() == pytest.approx(0.25) and d[-1].item() == pytest.approx(5.0) and len(d) == 64
    assert torch.allclose(d[1:] / d[:-1], (d[1] / d[0]).expand(63))  # log-spaced


def _identity_batch(cfg, S, tx=None):
    W, H = cfg.image_wh
    K = torch.tensor([[0.8 * W, 0, (W - 1) / 2], [0, 0.8 * W, (H - 1) / 2], [0, 0, 1.0]])[None]
    cur = torch.eye(4)[None]
    src = torch.eye(4).repeat(1, S, 1, 1)
    if tx is not None:
        src[:, :, 0, 3] = tx
    return K, cur, src


def test_edge_forward_shapes_and_gradients():
    cfg = CONFIGS["edge"]
    torch.manual_seed(0)
    net = DoubleTake(cfg)
    W, H = cfg.image_wh
    K, cur, src = _identity_batch(cfg, cfg.sources, torch.linspace(-0.2, 0.2, cfg.sources))
    outs = net(torch.randn(2, 3, H, W), torch.randn(2, cfg.sources, 3, H, W), K.repeat(2, 1, 1),
               cur.repeat(2, 1, 1), src.repeat(2, 1, 1, 1))
    assert [tuple(o.shape) for o in outs] == [(2, 1, H // s, W // s) for s in (16, 8, 4, 2)]
    lo, hi = torch.log(torch.tensor(cfg.min_depth_m)), torch.log(torch.tensor(cfg.max_depth_m))
    assert all(((o >= lo) & (o <= hi)).all() for o in outs)
    sum(o.mean() for o in outs).backward()
    assert net.hint_mlp[0].weight.grad is not None and net.matching.head[0].weight.grad.abs().sum() > 0


def test_no_hint_is_coded_as_minus_one_and_zero_confidence():
    cfg = CONFIGS["edge"]
    torch.manual_seed(1)
    net = DoubleTake(cfg).eval()
    W, H = cfg.image_wh
    K, cur, src = _identity_batch(cfg, cfg.sources, torch.linspace(-0.2, 0.2, cfg.sources))
    x = (torch.randn(1, 3, H, W), torch.randn(1, cfg.sources, 3, H, W), K, cur, src)
    with torch.no_grad():
        a = net(*x)[-1]
        b = net(*x, torch.zeros(1, 1, H // 2, W // 2), torch.rand(1, 1, H // 2, W // 2))[-1]
        c = net(*x, torch.full((1, 1, H // 2, W // 2), 1.5), torch.ones(1, 1, H // 2, W // 2))[-1]
    assert torch.equal(a, b)          # depth 0 = no hint, whatever the confidence says
    assert not torch.allclose(a, c)   # a hint changes the prediction


def test_plane_sweep_finds_the_true_depth():
    """A source camera moved sideways sees the current features shifted by the disparity
    f*t/d: the warped features match the current ones best at the plane of the true depth."""
    cfg = CONFIGS["edge"]
    torch.manual_seed(2)
    w, h = 64, 48
    K_cv = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])[None]
    planes = plane_depths(cfg)
    j = 12
    d_true = planes[j].item()
    shift = 3                                           # pixels at the cost-volume size
    tx = shift * d_true / 40.0
    base = torch.randn(1, cfg.feat_channels, h, w + 8)
    cur_f = base[..., 4:4 + w]
    # source camera at x = +tx: a point at depth d appears `shift` pixels further left
    src_f = base[..., 4 + shift:4 + shift + w][:, None].repeat(1, 1, 1, 1, 1)
    world_T_src = torch.eye(4)[None, None].clone()
    world_T_src[0, 0, 0, 3] = tx
    c = cfg.__class__(**{**cfg.__dict__, "sources": 1})
    g = sweep_geometry(K_cv, torch.eye(4)[None], world_T_src)
    vol = feature_volume(c, cur_f, src_f, g["K_cv"], g["invK_cv"], g["src_T_cur"], g["world_R_cur"], g["world_R_src"])
    C = cfg.feat_channels
    warped = vol[:, C + 4:C + 4 + C]                    # per-source block starts after cur feats, depth, ray
    err = (warped - cur_f[:, :, None]).abs().mean(dim=(0, 1, 3))[:, 8:-8].mean(-1)  # per plane
    assert int(err.argmin()) == j and err[j] < 1e-4


@pytest.mark.parametrize("name", ["edge", "paper"])
def test_factorised_matching_mlp_equals_mlp_on_full_volume(name):
    """match_scores (first layer split by input group) gives the matching MLP's output on the
    full concatenated metadata volume, for random weights, features and poses."""
    cfg = CONFIGS[name]
    torch.manual_seed(5)
    net = DoubleTake(cfg).eval()
    W, H = cfg.image_wh
    S, C, w, h = cfg.sources, cfg.feat_channels, W // 4, H // 4
    if name == "paper":                         # a smaller image keeps the reference volume small
        w, h = 32, 24
    K = torch.tensor([[0.8 * w * 4, 0, w * 2.0], [0, 0.8 * w * 4, h * 2.0], [0, 0, 1]])[None]
    world_T_src = torch.eye(4).repeat(1, S, 1, 1)
    world_T_src[0, :, :3, 3] = torch.randn(S, 3) * 0.2
    ang = torch.randn(S) * 0.2
    world_T_src[0, :, 0, 0], world_T_src[0, :, 0, 2] = ang.cos(), ang.sin()
    world_T_src[0, :, 2, 0], world_T_src[0, :, 2, 2] = -ang.sin(), ang.cos()
    g = sweep_geometry(cost_volume_K(K), torch.eye(4)[None], world_T_src)
    cur_f, src_f = torch.randn(1, C, h, w), torch.randn(1, S, C, h, w)
    with torch.no_grad():
        ref = net.match_mlp(feature_volume(cfg, cur_f, src_f, g["K_cv"], g["invK_cv"], g["src_T_cur"],
                                           g["world_R_cur"], g["world_R_src"]))
        got = match_scores(cfg, net.match_mlp, cur_f, src_f, g)
    assert got.shape == ref.shape == (1, 1, cfg.planes, h, w)
    assert (got - ref).abs().max() < 1e-4 * max(1.0, float(ref.abs().max()))


def test_onnx_export_matches_torch(tmp_path):
    """Both exported graphs agree with torch to 1e-3 in log depth (fp32, onnxruntime CPU)."""
    import numpy as np
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx", reason="onnx is the `train` extra")
    from models.export import PREDICT_INPUTS, _Predict, example_inputs, export
    torch.manual_seed(3)
    net = DoubleTake(CONFIGS["edge"]).eval()
    paths = export(net, tmp_path)
    ex = example_inputs(net)
    enc = ort.InferenceSession(str(paths["encoder"]), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        ref_f = net.matching(ex["cur_rgb"]).numpy()
        ref = _Predict(net)(*[ex[k] for k in PREDICT_INPUTS]).numpy()
    got_f = enc.run(None, {"rgb": ex["cur_rgb"].numpy()})[0]
    assert np.abs(got_f - ref_f).max() < 1e-3
    pred = ort.InferenceSession(str(paths["predict"]), providers=["CPUExecutionProvider"])
    got = pred.run(None, {k: ex[k].numpy() for k in PREDICT_INPUTS})[0]
    assert got.shape == (1, 1, 96, 128)
    assert np.abs(got - ref).max() < 1e-3


def test_training_gemm_path_equals_the_exported_conv3d_path():
    """The matching and Hint MLPs run as batched GEMMs in training and as Conv3d / MatMul in
    ONNX export (`PointwiseMLP`, `_gemm`): same outputs and gradients, hinted and not."""
    cfg = CONFIGS["edge"]
    torch.manual_seed(3)
    net = DoubleTake(cfg)
    W, H = cfg.image_wh
    K, cur, src = _identity_batch(cfg, cfg.sources, torch.linspace(-0.2, 0.2, cfg.sources))
    B = 2
    args = (torch.randn(B, 3, H, W), torch.randn(B, cfg.sources, 3, H, W), K.repeat(B, 1, 1),
            cur.repeat(B, 1, 1), src.repeat(B, 1, 1, 1))
    hint = torch.rand(B, 1, H // 2, W // 2) * 3
    hint[0, :, :20] = 0                                         # some pixels without a hint
    conf = torch.rand(B, 1, H // 2, W // 2)

    conv3d_calls = []
    for m in net.modules():
        if isinstance(m, torch.nn.Conv3d):
            m.register_forward_hook(lambda mod, i, o: conv3d_calls.append(mod))

    def run(export_path: bool):
        net.zero_grad()
        conv3d_calls.clear()
        with export_layout() if export_path else contextlib.nullcontext():
            outs = net(*args, hint, conf)
        sum((o * torch.linspace(0.5, 1.5, o.numel()).reshape(o.shape)).mean() for o in outs).backward()
        return ([o.detach() for o in outs],
                {k: p.grad.clone() for k, p in net.named_parameters() if p.grad is not None}, len(conv3d_calls))

    outs_conv, grads_conv, calls_conv = run(True)
    outs_gemm, grads_gemm, calls_gemm = run(False)
    # the two runs took different paths: the first layer of the matching MLP is split into
    # products in both, its other two layers and the Hint MLP's three are Conv3d calls in one
    assert (calls_conv, calls_gemm) == (5, 0)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(outs_conv, outs_gemm))
    assert grads_conv.keys() == grads_gemm.keys()
    compared = 0
    for k, g in grads_conv.items():
        scale = g.abs().max()
        if scale < 1e-6:            # biases before a batch norm: zero up to rounding either way
            continue
        assert (g - grads_gemm[k]).abs().max() <= 1e-3 * scale, k
        compared += 1
    assert compared > 50 and any(k.startswith("match_mlp.") for k in grads_conv) \
        and grads_conv["hint_mlp.0.weight"].abs().max() > 1e-6


def test_bf16_autocast_keeps_the_sweep_geometry_and_the_depth_heads_in_fp32(monkeypatch):
    """`models.train --autocast bf16`: the convolutions run in bfloat16, but the plane sweep's
    pixel coordinates and pose products and the log-depth heads stay fp32 (`_full_precision`),
    so the outputs are fp32 and near the fp32 network's."""
    import models.network as network
    cfg = CONFIGS["edge"]
    torch.manual_seed(5)
    net = DoubleTake(cfg).eval()
    W, H = cfg.image_wh
    K, cur, src = _identity_batch(cfg, cfg.sources, torch.linspace(-0.2, 0.2, cfg.sources))
    args = (torch.randn(1, 3, H, W), torch.randn(1, cfg.sources, 3, H, W), K, cur, src,
            torch.rand(1, 1, H // 2, W // 2) * 3, torch.rand(1, 1, H // 2, W // 2))
    seen = {"sweep": [], "heads": [], "convs": []}
    sweep = network._sweep_parts

    def recording_sweep(*a, **k):
        seen["sweep"].append((torch.is_autocast_enabled("cpu"),
                              {x.dtype for x in a if torch.is_tensor(x)}))
        return sweep(*a, **k)

    monkeypatch.setattr(network, "_sweep_parts", recording_sweep)
    for m in net.heads:
        m.register_forward_hook(lambda mod, i, o: seen["heads"].append((i[0].dtype, o.dtype)))
    net.image.stages[2].c1.register_forward_hook(lambda mod, i, o: seen["convs"].append(o.dtype))
    with torch.no_grad():
        ref = net(*args)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = net(*args)
    assert seen["convs"] == [torch.float32, torch.bfloat16]          # autocast did act
    assert seen["sweep"] == [(False, {torch.float32})] * 2
    assert seen["heads"] == [(torch.float32, torch.float32)] * 8
    assert all(o.dtype == torch.float32 for o in low)
    d = (ref[-1] - low[-1]).abs()
    assert d.mean() < 5e-3 and d.max() < 5e-2, (float(d.mean()), float(d.max()))
