"""Training hints from the network's own no-hint predictions (the paper's recipe, issue 4).

For each sequence: predict every frame that has sources without a hint, fuse the predictions in
frame order into an `edge_app` TSDF and
- the *partial* hint of frame i is rendered before frame i is fused (the TSDF of the frames
  before it, as incremental mode sees it at run time);
- the *full* hint of frame i is rendered from the TSDF of the whole sequence.
Hints and confidences are stored at the output size as float16 in `OUT/<sequence>.npz`, so a
resumed run reuses them.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from edge_app.frame import scale_K
from edge_app.tsdf_map import TsdfMap

from .data import HINT_FULL, HINT_PARTIAL, TrainSequence, TrainSet

INCREMENTAL_MIN_CONFIDENCE = 0.025


@torch.no_grad()
def predict_no_hint(net, seq: TrainSequence, dev, batch: int = 4) -> dict[int, np.ndarray]:
    """{frame: predicted depth (h,w) metres} for every frame of `seq` with sources."""
    ds = TrainSet([seq], net.cfg.sources, augment=False)
    net.eval()
    out = {}
    for i in range(0, len(ds), batch):
        items = [ds[j] for j in range(i, min(len(ds), i + batch))]
        b = {k: v.to(dev) for k, v in torch.utils.data.default_collate(items).items() if torch.is_tensor(v)}
        pred = torch.exp(net(b["cur_rgb"], b["src_rgb"], b["K"], b["world_T_cur"], b["world_T_src"])[-1])
        for j, p in zip(range(i, i + len(items)), pred[:, 0].cpu().numpy()):
            out[ds.items[j][1]] = p
    return out


def sequence_hints(net, seq: TrainSequence, dev) -> dict:
    """Partial and full hints (depth, confidence) for every frame of `seq` (0 where none)."""
    preds = predict_no_hint(net, seq, dev)
    N, h, w = seq.depth.shape
    W, H = seq.rgb.shape[2], seq.rgb.shape[1]
    K_out = [scale_K(K, (W, H), (w, h)) for K in seq.K]
    tsdf = TsdfMap()
    part = np.zeros((2, N, h, w), np.float16)
    full = np.zeros((2, N, h, w), np.float16)
    for i in range(N):
        d, c = tsdf.render(K_out[i], seq.poses[i], (w, h), min_confidence=INCREMENTAL_MIN_CONFIDENCE)
        part[0, i], part[1, i] = d, c
        if i in preds:
            tsdf.integrate(preds[i].astype(np.float32), K_out[i], seq.poses[i])
    for i in range(N):
        d, c = tsdf.render(K_out[i], seq.poses[i], (w, h))
        full[0, i], full[1, i] = d, c
    return {HINT_PARTIAL: (part[0], part[1]), HINT_FULL: (full[0], full[1])}


def hints_for_sequences(net, seqs: list[TrainSequence], out_dir, dev, log=print, deadline: float | None = None) -> bool:
    """Attach hints to every sequence (computed once, then loaded from `out_dir`). Stops before
    a sequence that would start after `deadline` (time.perf_counter() seconds) and returns
    False; the next call continues where this one stopped."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    todo = [s for s in seqs if not (out / f"{s.name}.npz").is_file()]
    done = 0
    for s in seqs:
        p = out / f"{s.name}.npz"
        if not p.is_file() and deadline is not None and time.perf_counter() > deadline:
            log(f"hints: stopped at the chunk's time limit, {len(todo) - done} sequences left for the next run")
            net.train()
            return False
        if not p.is_file():
            h = sequence_hints(net, s, dev)
            tmp = p.with_name(p.stem + ".tmp.npz")
            np.savez(tmp, part_d=h[HINT_PARTIAL][0], part_c=h[HINT_PARTIAL][1],
                     full_d=h[HINT_FULL][0], full_c=h[HINT_FULL][1])
            tmp.replace(p)
            done += 1
            rate = done / (time.perf_counter() - t0)
            log(f"hints {s.name}: {len(s)} frames [{done}/{len(todo)}, ETA {(len(todo) - done) / rate / 60:.1f} min]")
        with np.load(p) as npz:                 # each npz[key] decodes again: read every array once
            z = {k: npz[k] for k in ("part_d", "part_c", "full_d", "full_c")}
        if any(len(v) != len(s) for v in z.values()):
            raise ValueError(f"{p}: hints for {len(z['full_d'])} frames, but {s.name} has {len(s)} "
                             "(made for another version of the sequence?)")
        s.hints = {HINT_PARTIAL: (z["part_d"], z["part_c"]), HINT_FULL: (z["full_d"], z["full_c"])}
    net.train()
    return True
