"""Rebuild a training checkpoint from a shipped model folder's fp32 ONNX files (issue 4).

    python -m models.recover --model models/edge --data /path/to/synth --out runs/edge

Checkpoints live outside git (a run folder is tens of MB and machine-local); the shipped fp32
graphs hold every weight the deployed network uses, so a lost run can resume from them. What
the export changed, and how it is undone:

- BatchNorm was folded into the convolution before it: the folded weights go into the
  convolution and the norm becomes an identity, then its scale and shift are set to the
  statistics of its input on training batches, so that it is still the identity in eval mode
  and close to it in train mode (batch statistics), where training continues;
- the matching MLP's first layer was split by input group (`network.match_scores`) and
  constant-folded: the pieces are put back into one weight;
- the coarse output heads (strides 16, 8, 4) are not in the graph (only the finest output is
  exported): they are fitted to the ground truth with everything else frozen.

The recovered network reproduces the fp32 graph's output (checked by exporting it again). The
optimiser state is not recoverable; the checkpoint restarts it with a learning-rate warm-up.

A run that is not shipped can be kept the same way, smaller: `--compact RUN --to FILE` writes its
weights in float16 with its step, sample count and validation history (4.7 MB for `edge`,
against 28 MB for last.pt with the optimiser), and `--from-compact FILE --out RUN` makes a
checkpoint of it again, with a fresh optimiser and a warm-up. A hint-stage run's hints and weight
average (`--ema`) are not in the file: the resumed run makes its hints again from these weights at
its first step (past `--hint-from`), as `--hint-refresh-every` would, and starts a new average.

    python -m models.recover --compact RUN --to FILE.pt
    python -m models.recover --from-compact FILE.pt --out RUN [--warmup 300]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
import torch.nn as nn
from onnx import numpy_helper

from .export import PREDICT_INPUTS, _Predict, example_inputs, export
from .losses import log_l1
from .network import CONFIGS, DoubleTake, export_layout, plane_depths

UNEXPORTED = ("heads.0.", "heads.1.", "heads.2.")


def _conv_call_order(module: nn.Module, run) -> list[nn.Module]:
    """Convolutions in the order a forward pass calls them (the order of the traced graph, so
    in the export layout, where the per-(plane, pixel) MLPs are Conv3d calls)."""
    order, hooks = [], []
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            hooks.append(m.register_forward_hook(lambda mod, i, o: order.append(mod)))
    try:
        with torch.no_grad(), export_layout():
            run()
    finally:
        for h in hooks:
            h.remove()
    return order


def _graph_convs(path: Path) -> tuple[list, dict, onnx.ModelProto]:
    model = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    convs = [n for n in model.graph.node if n.op_type == "Conv"]
    return convs, inits, model


def _following_norm(net: nn.Module) -> dict[nn.Module, nn.BatchNorm2d]:
    """conv -> the BatchNorm applied to its output (stems, blocks and skips of the encoders)."""
    pairs = {}
    for m in net.modules():
        if isinstance(m, nn.Sequential):
            for a, b in zip(m, list(m)[1:]):
                if isinstance(a, nn.Conv2d) and isinstance(b, nn.BatchNorm2d):
                    pairs[a] = b
        for cname, nname in (("c1", "n1"), ("c2", "n2")):
            c, n = getattr(m, cname, None), getattr(m, nname, None)
            if isinstance(c, nn.Conv2d) and isinstance(n, nn.BatchNorm2d):
                pairs[c] = n
    return pairs


def _set_identity(bn: nn.BatchNorm2d) -> None:
    with torch.no_grad():
        bn.weight.fill_(1.0)
        bn.bias.zero_()
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)


def _load_convs(convs_torch: list, convs_onnx: list, inits: dict, norms: dict, graph: str) -> None:
    if len(convs_torch) != len(convs_onnx):
        raise ValueError(f"{graph}: the graph has {len(convs_onnx)} convolutions, the network "
                         f"{len(convs_torch)}: not this configuration's export")
    for k, (mod, node) in enumerate(zip(convs_torch, convs_onnx)):
        w = inits.get(node.input[1])
        b = inits.get(node.input[2]) if len(node.input) > 2 else None
        if w is None or b is None or tuple(w.shape) != tuple(mod.weight.shape):
            raise ValueError(f"{graph}: convolution {k} ({node.name}) does not match the network's "
                             f"{tuple(mod.weight.shape)} (graph weight {None if w is None else w.shape})")
        with torch.no_grad():
            mod.weight.copy_(torch.from_numpy(np.array(w)))
            mod.bias.copy_(torch.from_numpy(np.array(b)))
        if mod in norms:
            _set_identity(norms[mod])


def _match_mlp_first_layer(net: DoubleTake, model: onnx.ModelProto, inits: dict) -> None:
    """Reassemble `match_mlp[0]` from the folded pieces of `match_scores`, in the order they
    appear in the graph: MatMuls with [cur feats, cur ray, src feats, src scalars, src rays,
    pose] weights, Adds with [bias, plane-depth term]."""
    cfg = net.cfg
    C, S, D = cfg.feat_channels, cfg.sources, cfg.planes
    mats = [inits[i] for n in model.graph.node if n.op_type == "MatMul" for i in n.input if i in inits]
    adds = [inits[i] for n in model.graph.node if n.op_type == "Add" for i in n.input if i in inits]
    if len(mats) != 6 or len(adds) < 2:
        raise ValueError(f"predict graph: expected 6 MatMul and 2 Add weights of the matching MLP, "
                         f"found {len(mats)} and {len(adds)}")
    Wcf, Wcr, Wf, Wsc, Wr, Wp = mats
    bias, depth_term = adds[0].reshape(-1), adds[1].reshape(-1, D)            # (k,), (k, D)
    k = Wcf.shape[0]
    depths = plane_depths(cfg).numpy()
    wd = (depth_term / depths[None]).mean(1)
    if np.abs(wd[:, None] * depths[None] - depth_term).max() > 1e-4 * max(1.0, np.abs(depth_term).max()):
        raise ValueError("predict graph: the plane-depth term is not a per-channel multiple of the plane depths")
    Ws = np.concatenate([Wf.reshape(k, S, C), Wsc.reshape(k, S, 4), Wr.reshape(k, S, 3), Wp.reshape(k, S, 3)], 2)
    W = np.concatenate([Wcf, wd[:, None], Wcr, Ws.reshape(k, -1)], 1)
    first = net.match_mlp[0]
    if W.size != first.weight.numel() or bias.shape[0] != first.out_channels:
        raise ValueError(f"predict graph: matching MLP weight of {W.shape} does not fit {tuple(first.weight.shape)}")
    with torch.no_grad():
        first.weight.copy_(torch.from_numpy(W.reshape(first.weight.shape)))
        first.bias.copy_(torch.from_numpy(bias))


def load_from_onnx(net: DoubleTake, model_dir: Path) -> list[str]:
    """Fill `net` from `model_dir/{encoder,predict}.fp32.onnx`; BatchNorms become identities.
    Returns the parameter names the graphs do not hold (the coarse heads)."""
    model_dir = Path(model_dir)
    norms = _following_norm(net)
    enc_convs, enc_inits, _ = _graph_convs(model_dir / "encoder.fp32.onnx")
    W, H = net.cfg.image_wh
    order = _conv_call_order(net.matching, lambda: net.matching.eval()(torch.zeros(1, 3, H, W)))
    _load_convs(order, enc_convs, enc_inits, norms, "encoder graph")
    pred_convs, pred_inits, pred_model = _graph_convs(model_dir / "predict.fp32.onnx")
    ex = example_inputs(net)
    wrapped = _Predict(net).eval()
    order = _conv_call_order(wrapped, lambda: wrapped(*(ex[k] for k in PREDICT_INPUTS)))
    order = [m for m in order if not any(m is net.heads[i] for i in range(3))]
    _load_convs(order, pred_convs, pred_inits, norms, "predict graph")
    _match_mlp_first_layer(net, pred_model, pred_inits)
    return [n for n, _ in net.named_parameters() if n.startswith(UNEXPORTED)]


@torch.no_grad()
def calibrate_norms(net: DoubleTake, batches: list[dict]) -> None:
    """Set each (identity) BatchNorm to the mean and variance of its input over `batches`:
    eval output unchanged, train-mode output close to it."""
    from .train import forward
    stats, hooks = {}, []
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            def hook(mod, inp, out):
                x = inp[0].transpose(0, 1).flatten(1).double()
                s = stats.setdefault(mod, [0, 0.0, 0.0])
                s[0] += x.shape[1]
                s[1] = s[1] + x.sum(1)
                s[2] = s[2] + (x * x).sum(1)
            hooks.append(m.register_forward_hook(hook))
    net.eval()
    try:
        for b in batches:
            forward(net, b)
    finally:
        for h in hooks:
            h.remove()
    for mod, (n, s1, s2) in stats.items():
        mean = s1 / n
        var = (s2 / n - mean * mean).clamp(min=0)
        mod.running_mean.copy_(mean.float())
        mod.running_var.copy_(var.float())
        mod.weight.copy_(torch.sqrt(var + mod.eps).float())
        mod.bias.copy_(mean.float())


def fit_heads(net: DoubleTake, batches: list[dict], steps: int, log=print) -> list[float]:
    """Train only the coarse heads (strides 16, 8, 4) on log L1 at their own scales; the rest is
    frozen and in eval mode, so the finest output, which the graph fixes, does not move."""
    from .train import forward
    heads = [p for i in range(3) for p in net.heads[i].parameters()]
    opt = torch.optim.Adam(heads, lr=3e-3)
    net.eval()
    losses = []
    for step in range(steps):
        b = batches[step % len(batches)]
        outs = forward(net, b)
        loss = log_l1(outs[:3][::-1], b["gt"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if (step + 1) % 25 == 0:
            log(f"heads step {step + 1}/{steps}: log L1 (3 coarse scales) {np.mean(losses[-25:]):.4f}")
    for p in net.parameters():
        p.grad = None
    return losses


def graph_parity(net: DoubleTake, model_dir: Path) -> dict[str, float]:
    """Max abs difference between the shipped fp32 graphs and the recovered network's export,
    on the export's example inputs (features and log depth)."""
    ex = example_inputs(net)
    W, H = net.cfg.image_wh
    rgb = np.random.default_rng(0).normal(size=(1, 3, H, W)).astype(np.float32)
    feeds = {k: v.numpy() for k, v in ex.items()}
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        paths = export(net, tmp)
        for name, inputs in (("encoder", {"rgb": rgb}), ("predict", feeds)):
            a = ort.InferenceSession(str(Path(model_dir) / f"{name}.fp32.onnx"), providers=["CPUExecutionProvider"])
            b = ort.InferenceSession(str(paths[name]), providers=["CPUExecutionProvider"])
            res[name] = float(np.abs(a.run(None, inputs)[0] - b.run(None, inputs)[0]).max())
    return res


COMPACT_FORMAT = "edge-compact-weights"


def compact(run: Path, to: Path) -> dict:
    """A run's last.pt as float16 weights with its step, samples, time and validation history."""
    from .train import CKPT, save_ckpt
    ck = torch.load(Path(run) / CKPT, map_location="cpu", weights_only=False)
    if Path(to).exists():
        raise SystemExit(f"{to} exists: refusing to overwrite it")
    val = Path(run) / "val.jsonl"
    out = {"format": COMPACT_FORMAT, "version": 1, "config": ck["config"],
           "net": {k: v.half() if v.is_floating_point() else v for k, v in ck["net"].items()},
           "state": {k: ck["state"][k] for k in ("step", "samples_seen", "train_seconds", "hints") if k in ck["state"]},
           "args": ck.get("args", {}),
           "validation": [json.loads(x) for x in val.read_text().splitlines() if x.strip()] if val.is_file() else []}
    Path(to).parent.mkdir(parents=True, exist_ok=True)
    save_ckpt(Path(to), out)
    return out


def from_compact(path: Path, run: Path, warmup: int) -> dict:
    """RUN/last.pt from a compact file: float32 weights, a fresh AdamW and a `warmup`-step warm-up."""
    from .train import CKPT
    c = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(c, dict) or c.get("format") != COMPACT_FORMAT:
        raise SystemExit(f"{path}: not a compact weights file ({COMPACT_FORMAT})")
    ck_path = Path(run) / CKPT
    if ck_path.exists():
        raise SystemExit(f"{ck_path} exists: refusing to overwrite a run's checkpoint")
    net = DoubleTake(CONFIGS[c["config"]])
    net.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in c["net"].items()})
    # hints None (`restart_checkpoint`): a hint-stage run makes them again from these weights
    return restart_checkpoint(run, net, c["config"], c["state"], float(c["args"].get("lr", 2e-4)), warmup,
                              str(path), {**c["args"], "recovered_from": str(path)}, c["validation"],
                              hints_before=c["state"].get("hints"))


def restart_checkpoint(run: Path, net: DoubleTake, config_name: str, saved: dict, lr: float, warmup: int,
                       recovered_from: str, args: dict, validation: list, **extra) -> dict:
    """RUN/last.pt for `net` at `saved`'s step (and sample count and training time) with a fresh
    AdamW, a `warmup`-step warm-up and no hints yet, and `validation` appended to RUN/val.jsonl:
    what `models.train` resumes from after a recovery."""
    from .train import CKPT, save_ckpt
    step = int(saved.get("step", 0))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    state = {"step": step, "epoch": 0, "pos": 0, "hints": None, "samples_seen": int(saved.get("samples_seen", 0)),
             "train_seconds": float(saved.get("train_seconds", 0.0)), "warm_from": step, "warmup": warmup,
             "recovered_from": recovered_from, **extra}
    Path(run).mkdir(parents=True, exist_ok=True)
    ck = {"config": config_name, "net": net.state_dict(), "opt": opt.state_dict(), "state": state, "args": args}
    save_ckpt(Path(run) / CKPT, ck)
    with open(Path(run) / "val.jsonl", "a") as f:
        for rec in validation:
            f.write(json.dumps(rec) + "\n")
    return ck


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=Path("models/edge"), help="shipped model folder")
    ap.add_argument("--data", type=Path, help="root written by `python -m models.scenes` (from a model folder)")
    ap.add_argument("--out", type=Path, help="run folder to write last.pt into")
    ap.add_argument("--batches", type=int, default=24, help="training batches for norms and heads")
    ap.add_argument("--head-steps", type=int, default=150)
    ap.add_argument("--warmup", type=int, default=300, help="learning-rate warm-up after the restart")
    ap.add_argument("--compact", type=Path, metavar="RUN", help="write RUN's weights as a compact file (--to)")
    ap.add_argument("--to", type=Path, help="the compact file to write")
    ap.add_argument("--from-compact", type=Path, metavar="FILE", help="make --out's checkpoint from a compact file")
    a = ap.parse_args(argv)
    if a.compact is not None:
        if a.to is None:
            raise SystemExit("--compact RUN needs --to FILE")
        c = compact(a.compact, a.to)
        print(f"wrote {a.to} ({a.to.stat().st_size / 1e6:.1f} MB): step {c['state']['step']}, "
              f"{len(c['validation'])} validation records")
        return 0
    if a.out is None:
        raise SystemExit("give --out RUN (and --data DIR, or --from-compact FILE)")
    if a.from_compact is not None:
        ck = from_compact(a.from_compact, a.out, a.warmup)
        print(f"wrote {a.out}/last.pt at step {ck['state']['step']} (fresh optimiser, {a.warmup}-step warm-up)")
        return 0
    if a.data is None:
        raise SystemExit("--data DIR is needed to rebuild a checkpoint from a model folder")
    from .data import TrainSet
    from .train import CKPT, _batch_to, load_split

    manifest = json.loads((a.model / "manifest.json").read_text())
    cfg = CONFIGS[manifest["config"]["name"]]
    model_id = f"{manifest['name']}-fp32-{manifest['files']['fp32']['predict']['sha256'][:12]}"
    ck = a.out / CKPT
    if ck.exists():
        raise SystemExit(f"{ck} exists: refusing to overwrite a run's checkpoint")
    torch.manual_seed(0)
    net = DoubleTake(cfg)
    missing = load_from_onnx(net, a.model)
    print(f"loaded {model_id}: not in the graphs: {missing}")
    seqs = load_split(a.data, "train", cfg.image_wh)
    ds = TrainSet(seqs, cfg.sources, augment=True, seed=1)
    rng = np.random.default_rng(1)
    batches = [_batch_to(torch.utils.data.default_collate([ds[int(i)] for i in rng.choice(len(ds), 4)]), "cpu")
               for _ in range(a.batches)]
    t0 = time.perf_counter()
    calibrate_norms(net, batches)
    fit_heads(net, batches, a.head_steps)
    parity = graph_parity(net, a.model)
    print(f"norms and heads in {time.perf_counter() - t0:.0f} s; parity with the shipped fp32 graphs: {parity}")
    if max(parity.values()) > 1e-3:
        raise SystemExit(f"recovered network differs from the graphs by {parity}: not writing a checkpoint")
    tr = manifest.get("training", {})
    saved = restart_checkpoint(a.out, net, cfg.name, {**tr, "step": tr.get("steps", 0)}, float(tr.get("lr", 2e-4)),
                               a.warmup, model_id, {"recovered_from": str(a.model)}, tr.get("validation", []))
    print(f"wrote {ck} at step {saved['state']['step']} (validation history copied to {a.out / 'val.jsonl'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
