"""Train the DoubleTake network from scratch on the synthetic rooms (issue 4).

    python -m models.train --config edge --data /path/to/synth --out runs/edge --hours 2

Resumable: `OUT/last.pt` (network, optimiser, step, data order) is written every few minutes
and at the end; running the same command again continues from it. Runs unchanged on a CUDA GPU
(`--device cuda`, the default when one is present).

Two stages, as in the paper: steps before `--hint-from` train without hints; at that step the
network predicts every training and validation frame without a hint, the predictions are fused
into TSDFs (`models.hints`), and from then on samples get no hint (50%), a hint from the whole
sequence's TSDF (25%) or from the TSDF of the frames before the current one (25%).

`--train-only hint-mlp` fine-tunes the Hint MLP alone on the sequences that have hints: the rest of
the network is frozen (eval mode), and a keep term holds the Hint MLP's output on no-hint inputs
(|hint - plane| = -1) at its starting weights, so the no-hint depth stays that of the starting
network while the network learns to read hints.

`--keep-no-hint W` (with `--train-only all`) fine-tunes the whole network while its samples without
a hint learn from the network the fine-tune started from instead of the ground truth (W times the
squared difference of the finest log depth): the no-hint depth is held there while the hinted
samples teach every layer, not only the Hint MLP, to read a hint. Why: a Hint MLP trained alone
over frozen features read truth hints with a near bias and a restart of the whole network on the
rooms drifted its 7-Scenes depth (README "Hint-MLP fine-tunes", "Restarts from the shipped model").

`--self-hints SHARE` (with `--keep-no-hint`) gives that share of the no-hint samples the held
network's own no-hint depth as their hint, and they still learn that depth: a hint that only
repeats what the cost volume says must not move the prediction (`self_hinted`).

`--teacher-exact-poses` (with `--keep-no-hint` and `--pose-noise`) gives the held network the true
source poses while the trainee sees the perturbed ones: the trainee learns to predict from poses a
little off what the held network predicts from exact ones. Why: a rotation of 0.25 deg per frame
on the rendered rooms' poses takes the shipped model from .084 to .124 Abs Rel, and the 7-Scenes
keyframes the consistency check passes disagree with their poses about that much (README "Is it the
kitchen's distance, its furniture, or its poses?"); plain pose noise without the held depth drifted
the kitchen (run S, README "Small pose noise").

`--ema DECAY` also keeps an exponential moving average of the weights (and BatchNorm statistics),
scored at every validation beside the trained weights (`ema_*` records) and packaged with
`models.package --weights ema`. The training itself is the same with or without it.

`--autocast bf16` runs the training forward passes in bfloat16 (the sweep geometry, depth heads and
losses stay fp32): 1.36x the steps per hour on this project's AVX-512 BF16 CPU with the same losses
(README "Training").

`--hint-refresh-every N` makes the hints again from the current network once the ones in use
are N steps old (a new `OUT/hints_stepS` folder; the old one can then be deleted).

`--hints-from RUN` takes the hints of another run instead of making them (19 min for 35 sequences here),
when that run made its `hints_stepS` from exactly the weights this run has at its hint start S
(e.g. two fine-tunes from the same recovered network); otherwise it refuses.

Logs: a progress line every `--log-every` steps (loss parts, samples/s, ETA) and validation
metrics on held-out seeds every `--val-every` steps, appended to `OUT/val.jsonl` together with
what the Hint MLP reads from a hint (`models.hint_response.summary`: score weight and pull at
confidence 0.05 and 0.5).
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from edge_app.metrics import depth_metrics

from .data import HINT_FULL, HINT_NONE, HINT_PARTIAL, TrainSet, load_sequence
from .hint_response import layers_from_state_dict, summary as hint_mlp_summary
from .losses import total_loss
from .network import CONFIGS, DoubleTake
from .package import CALIB_SCENES

CKPT = "last.pt"


class StopRequest:
    """Ctrl-C or SIGTERM while training: the step in hand finishes and the chunk ends with a
    checkpoint, as at `--hours`, so that stopping a run loses nothing. A second signal acts at
    once, as without this (the last periodic checkpoint is kept). Installed only in the main
    thread; the previous handlers come back on exit."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, log):
        self.log, self.signum, self._old, self._pid = log, None, {}, os.getpid()

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def _handle(self, signum, frame):
        if os.getpid() != self._pid:                # a forked batch loader: its parent stops it
            return
        if self.signum is not None:                 # the second one: the default behaviour now
            signal.signal(signum, self._old.get(signum, signal.SIG_DFL))
            signal.raise_signal(signum)
            return
        self.signum = signum
        self.log(f"{signal.Signals(signum).name}: stopping after this step with a checkpoint "
                 f"(again to stop at once)")

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False

    @property
    def exit_code(self) -> int:
        """0 when no signal came, else the shell's 128 + the signal's number."""
        return 0 if self.signum is None else 128 + int(self.signum)


def _batch_to(b: dict, dev) -> dict:
    return {k: (v.to(dev, non_blocking=True) if torch.is_tensor(v) else v) for k, v in b.items()}


AUTOCAST = ("none", "bf16")


def forward(net: DoubleTake, b: dict, autocast: str = "none"):
    """The network on a batch; the source poses it is given are the perturbed ones where
    `TrainSet(pose_noise=)` made them (the losses keep the true ones). `autocast="bf16"`
    (`--autocast`): convolutions and matrix products in bfloat16, the sweep geometry and the
    log-depth heads in fp32 (`network._full_precision`); the outputs are fp32 either way, and
    the losses run outside autocast (their projections need fp32)."""
    if autocast not in AUTOCAST:
        raise ValueError(f"autocast: one of {AUTOCAST}, got {autocast!r}")
    amp = (torch.autocast(b["cur_rgb"].device.type, dtype=torch.bfloat16) if autocast == "bf16"
           else contextlib.nullcontext())
    with amp:
        return net(b["cur_rgb"], b["src_rgb"], b["K"], b["world_T_cur"], b.get("world_T_src_in", b["world_T_src"]),
                   b["hint_depth"], b["hint_conf"])


def held_no_hint_loss(outs, b: dict, teacher: DoubleTake, weight: float, target=None, autocast: str = "none",
                      exact_poses: bool = False):
    """`--keep-no-hint`: the ground-truth losses on the batch's hinted samples, plus `weight` times
    the mean squared difference between the finest log depth and the teacher's on its samples
    without a hint (the teacher sees the same augmented input, with the true source poses where
    `exact_poses`; `target`: that log depth when `self_hinted` has already made it)."""
    none = torch.as_tensor(b["hint_kind"], device=outs[-1].device) == HINT_NONE
    loss, parts = outs[-1].new_zeros(()), {}
    if (~none).any():
        hinted = [o[~none] for o in outs[::-1]]
        loss, parts = total_loss(hinted, b["gt"][~none], b["K_out"][~none], b["world_T_cur"][~none],
                                 b["src_gt"][~none], b["world_T_src"][~none])
    keep = outs[-1].new_zeros(())
    if none.any():
        if target is None:
            target = teacher_no_hint(teacher, b, none, autocast, exact_poses)
        keep = ((outs[-1][none] - target) ** 2).mean()
    parts["keep"] = float(keep.detach())
    return loss + weight * keep, parts


@torch.no_grad()
def teacher_no_hint(teacher: DoubleTake, b: dict, none: torch.Tensor, autocast: str = "none",
                    exact_poses: bool = False) -> torch.Tensor:
    """The teacher's finest log depth on the batch's samples `none` (a mask), without a hint
    (in the trainee's `autocast`, so that both start equal). exact_poses (`--teacher-exact-poses`):
    the teacher is given the true source poses, not the perturbed ones the trainee sees, so that
    the trainee learns to predict from poses a little off what the teacher predicts from exact ones."""
    sub = {k: (v[none] if torch.is_tensor(v) and v.shape[:1] == none.shape else v) for k, v in b.items()
           if not (exact_poses and k == "world_T_src_in")}
    sub["hint_depth"], sub["hint_conf"] = torch.zeros_like(sub["hint_depth"]), torch.zeros_like(sub["hint_conf"])
    return forward(teacher, sub, autocast)[-1]


SELF_HINT_CONF = (0.02, 0.6)    # confidence range of `--self-hints` (training hints: median 0.04-0.09, p95 0.4-0.5)


def self_hinted(b: dict, teacher: DoubleTake, share: float, rng: np.random.Generator, autocast: str = "none",
                exact_poses: bool = False):
    """`--self-hints`: (the batch with `share` of its no-hint samples given the teacher's own no-hint
    depth as their hint, at one confidence per sample log-uniform in `SELF_HINT_CONF`; the
    teacher's no-hint log depth of all no-hint samples, their target in `held_no_hint_loss`, or
    None without any). They stay no-hint samples for the loss: a hint that repeats what the
    network would predict tells it nothing, so the depth must not move. Why: hinted with its own
    prediction, the model of 2026-12-25 moved its depth 2-3 % nearer and lost 13-33 % Abs Rel on a
    rendered room (README "A hint that repeats the prediction")."""
    none = torch.as_tensor(b["hint_kind"], device=b["gt"].device) == HINT_NONE
    if not none.any():
        return b, None
    target = teacher_no_hint(teacher, b, none, autocast, exact_poses)
    pick = torch.from_numpy(rng.random(int(none.sum())) < share).to(none.device)
    if pick.any():
        b = dict(b)
        idx = torch.nonzero(none).flatten()[pick]
        conf = np.exp(rng.uniform(*np.log(SELF_HINT_CONF), int(pick.sum()))).astype(np.float32)
        b["hint_depth"], b["hint_conf"] = b["hint_depth"].clone(), b["hint_conf"].clone()
        b["hint_depth"][idx] = torch.exp(target[pick]).to(b["hint_depth"].dtype)
        b["hint_conf"][idx] = torch.from_numpy(conf).to(b["hint_conf"])[:, None, None, None]
    return b, target


def depth_errors(pred, gt) -> dict:
    """Abs Rel, Abs Diff and δ<1.25 (%) per sample, averaged: `edge_app.metrics.depth_metrics`,
    the same definitions as every evaluation in the project."""
    per = [depth_metrics(g[0].cpu().numpy(), p[0].cpu().numpy()) for p, g in zip(pred, gt)]
    per = [m for m in per if m is not None]
    return {k: float(np.mean([m[k] for m in per])) if per else float("nan") for k in ("abs_rel", "abs_diff", "a25")}


@torch.no_grad()
def validate(net: DoubleTake, val: TrainSet, dev, batch: int, kinds=(HINT_NONE, HINT_FULL, HINT_PARTIAL)) -> dict:
    """Mean metrics over the fixed validation samples, without hints, with full-TSDF hints
    ("hint") and with the TSDF of the frames before each one ("hint_partial"); hinted kinds
    only once the validation sequences have hints."""
    modes = {m: m.training for m in net.modules()}     # per module: frozen norms stay frozen
    net.eval()
    res = {}
    for kind in kinds:
        if kind != HINT_NONE and not all(kind in s.hints for s in val.seqs):
            continue
        val.hint_mix = np.eye(3)[kind]
        acc = []
        for i in range(0, len(val), batch):
            b = _batch_to(torch.utils.data.default_collate([val[j] for j in range(i, min(len(val), i + batch))]), dev)
            pred = torch.exp(forward(net, b)[-1])
            acc.append((len(b["gt"]), depth_errors(pred, b["gt"])))
        n = sum(a for a, _ in acc)
        res[{HINT_NONE: "no_hint", HINT_FULL: "hint", HINT_PARTIAL: "hint_partial"}[kind]] = {
            k: sum(a * m[k] for a, m in acc) / n for k in acc[0][1]}
    for m, training in modes.items():
        m.train(training)
    return res


def real_validation(net: DoubleTake, dataset: Path, calib_seqs: list, frames=None, modes=("no-hint",)) -> dict:
    """{"real_<mode>": metrics} of the network as it would ship: exported and quantised like
    `models.package` (int8 scored; `calib_seqs` the run's first `CALIB_SCENES` training rooms,
    `CALIB_SAMPLES` feeds, so the score is the packaged model's), run through the runtime pipeline
    (`edge-app eval model --modes ...`) on a real dataset with ground truth, e.g. the 7-Scenes dev frames.

    Why: on 2026-12-17 synthetic validation improved (.089 -> .064) while 7-Scenes got much
    worse (.188 -> .273); a run has to see real data to know which checkpoint to keep. That is
    model selection on that dataset, and `models.package` records it in the manifest."""
    import tempfile

    from edge_app.datasets import open_sequence
    from edge_app.depth_model import DepthModel
    from edge_app.model_eval import evaluate_modes

    from .package import CALIB_SAMPLES, build_model_folder
    with tempfile.TemporaryDirectory() as tmp:
        build_model_folder(copy.deepcopy(net).cpu(), Path(tmp), calib_seqs, calib_samples=CALIB_SAMPLES)
        res = evaluate_modes(open_sequence(dataset), DepthModel(tmp, "int8"), list(modes), frames=frames)
    keep = ("abs_rel", "abs_diff", "a25", "scale_pred_over_gt", "frames")
    return {f"real_{r['mode'].replace('-', '_')}": {k: r["mean"][k] for k in keep if k in r["mean"]} for r in res}


def reuse_hints(src_run: Path, step: int, out: Path, net: DoubleTake, log=print) -> None:
    """`--hints-from`: hard-link (or copy) `src_run`'s hints made at `step`, and the network that made
    them, into `out`, after checking that this network is that one, weight for weight. The
    per-sequence files are checked against the sequences when they are loaded (`hints_for_sequences`)."""
    src_dir, src_net = src_run / f"hints_step{step}", src_run / f"hints_step{step}_net.pt"
    if not src_dir.is_dir() or not src_net.is_file():
        raise SystemExit(f"--hints-from: {src_run} has no hints made at step {step} ({src_dir.name}, {src_net.name})")
    theirs = torch.load(src_net, map_location="cpu", weights_only=False)["net"]
    ours = {k: v.detach().cpu() for k, v in net.state_dict().items()}
    if theirs.keys() != ours.keys() or not all(torch.equal(theirs[k], ours[k]) for k in ours):
        diff = max((float((theirs[k].float() - ours[k].float()).abs().max()) for k in ours
                    if k in theirs and theirs[k].shape == ours[k].shape), default=float("nan"))
        raise SystemExit(f"--hints-from: {src_net} is another network than this run's at step {step} "
                         f"(max |weight difference| {diff:.3g}): its hints would not be this network's; "
                         "run without --hints-from to make them")
    dst = out / src_dir.name
    dst.mkdir(parents=True)
    files = sorted(src_dir.glob("*.npz"))
    for f in files + [src_net]:
        target = (dst if f.suffix == ".npz" else out) / f.name
        try:
            os.link(f, target)
        except OSError:               # another file system
            shutil.copy2(f, target)
    log(f"hints: {len(files)} sequences reused from {src_dir} (made by the same weights)")


def load_split(root: Path, split: str, image_wh, log=print) -> list:
    """The split's rooms in memory, in seed order; read by several threads (image decoding
    releases the GIL: 160 rooms are minutes of a borrowed GPU's time read one by one)."""
    meta = json.loads((root / "splits.json").read_text())
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max(1, min(8, os.cpu_count() or 1))) as pool:
        seqs = list(pool.map(lambda seed: load_sequence(root / f"scene_{seed:05d}", image_wh), meta[split]))
    log(f"{split}: {len(seqs)} scenes, {sum(len(s) for s in seqs)} frames loaded in {time.perf_counter() - t0:.0f} s")
    return seqs


def save_ckpt(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _pair(text, flag: str, want: str, ok) -> tuple[float, float] | None:
    """'A,B' -> (A, B) where ok(A, B); None for None; SystemExit naming `flag` otherwise."""
    if text is None:
        return None
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 2 or not ok(*v):
        raise SystemExit(f"{flag}: want {want}, got {text!r}")
    return v


def _epoch_batches(train, seed: int, epoch: int, pos: int, batch: int, workers: int, pin: bool):
    """The epoch's batches (collated samples) from sample position `pos` on, in the order that
    `seed` and `epoch` fix. With `workers` > 0 a torch DataLoader assembles them in that many
    processes (forked: they share the loaded frames) with the same samples as in line, since each
    sample's augmentation depends only on (seed, epoch, index)."""
    order = np.random.default_rng([seed, epoch]).permutation(len(train))
    groups = [order[s:s + batch].tolist() for s in range(pos, len(order) - batch + 1, batch)]
    if workers <= 0:
        return (torch.utils.data.default_collate([train[i] for i in g]) for g in groups)
    return iter(torch.utils.data.DataLoader(train, batch_sampler=groups, num_workers=workers,
                                            collate_fn=torch.utils.data.default_collate, pin_memory=pin,
                                            prefetch_factor=4, multiprocessing_context="fork"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="edge", choices=sorted(CONFIGS))
    ap.add_argument("--data", required=True, type=Path, help="root written by `python -m models.scenes`")
    ap.add_argument("--extra", type=Path, action="append", default=[],
                    help="another training sequence (any reader format), e.g. ICL-NUIM; repeatable")
    ap.add_argument("--out", required=True, type=Path, help="run folder (checkpoints, logs, hints)")
    ap.add_argument("--steps", type=int, default=20000, help="total optimiser steps of the run")
    ap.add_argument("--hours", type=float, default=2.0, help="stop this chunk after this wall time")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=2e-4,
                    help="AdamW peak learning rate (the paper's 1e-4 is for pretrained encoders and "
                         "bigger batches; from scratch on a small budget a higher one learns faster)")
    ap.add_argument("--warmup", type=int, default=300, help="linear learning-rate warm-up steps")
    ap.add_argument("--hint-from", type=int, default=12000, help="step at which the hint stage starts")
    ap.add_argument("--hint-scenes", type=int, default=0,
                    help="make hints for only this many synthetic training rooms, evenly spread (0 = all); "
                         "the extra sequences and the validation rooms always get them. Hint generation "
                         "costs ~15 s per room on 2 CPU cores; samples of rooms without hints get none")
    ap.add_argument("--hint-refresh-every", type=int, default=0,
                    help="make the hints again from the current network when the hints in use are this many "
                         "steps old (0 = never): a network that has outgrown the one that made its hints "
                         "learns little from them. Idempotent across resumes")
    ap.add_argument("--hints-from", type=Path, default=None, metavar="RUN",
                    help="take RUN's hints_stepS instead of making them, if RUN made them from the very weights this "
                         "run has at its hint start S (refused otherwise); see above")
    ap.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                    help="also keep an exponential moving average of the weights with this decay per step, "
                         "e.g. 0.998 (a horizon of about 500 steps; 0 = off). Why: the learning rate stays at "
                         "its peak after the warm-up, and a run's 7-Scenes score moved .22-.28 between "
                         "validations 500 steps apart; an average of the recent weights is the usual remedy")
    ap.add_argument("--camera-augment", action="store_true",
                    help="also blur and pixel noise (models.data._jitter); experimental, off by default")
    ap.add_argument("--scale-augment", default=None, metavar="LO,HI",
                    help="scale each training sample's world by a log-uniform factor in [LO, HI] (depths, "
                         "hints and camera positions; images unchanged), e.g. 0.6,1.2; off by default")
    ap.add_argument("--pose-noise", default=None, metavar="DEG,M",
                    help="perturb the source poses the network is given: per-axis normal, with at most these "
                         "standard deviations (rotation degrees, translation metres; times a uniform factor per "
                         "sample), e.g. 2,0.03; the losses keep the true poses; off by default (models.data.TrainSet)")
    ap.add_argument("--baseline-noise", default=None, metavar="SHARE,MAX",
                    help="give that share of the hinted samples source poses whose positions relative to the "
                         "current camera are scaled by one factor, log-uniform in [1/MAX, MAX], e.g. 0.5,1.4: "
                         "the cost volume then agrees with a depth that many times the truth, and the hint is "
                         "what says so; the losses keep the true poses; off by default (models.data.TrainSet)")
    ap.add_argument("--freeze-norms", action="store_true",
                    help="keep every BatchNorm in eval mode (its running statistics, not the batch's; "
                         "statistics not updated; scale and shift still train), for fine-tuning")
    ap.add_argument("--val-every", type=int, default=1000)
    ap.add_argument("--val-samples", type=int, default=160)
    ap.add_argument("--real-val", type=Path, default=None,
                    help="a real dataset with ground truth (e.g. 7-Scenes dev) scored at every validation: "
                         "metrics of the int8 model through the runtime in --real-val-modes (~1 min per mode here)")
    ap.add_argument("--real-val-frames", type=int, default=None, help="only the first N frames of --real-val")
    ap.add_argument("--real-val-modes", default="no-hint",
                    help="comma-separated `edge-app eval model` modes scored on --real-val (e.g. no-hint,incremental)")
    ap.add_argument("--hint-mix", default="0.5,0.25,0.25",
                    help="probabilities of no hint, full-sequence hint, partial hint in the hint stage (the paper's mix)")
    ap.add_argument("--train-only", choices=("all", "hint-mlp"), default="all",
                    help="hint-mlp: train the Hint MLP alone, the rest frozen, no-hint output held (see above)")
    ap.add_argument("--truth-hints", type=float, default=0.0,
                    help="share of hinted training samples whose hint is the ground truth with an error that "
                         "follows the confidence (models.data.truth_hint); 0 = the paper's own-prediction hints only")
    ap.add_argument("--keep-weight", type=float, default=10.0,
                    help="--train-only hint-mlp: weight of the squared change of the Hint MLP's no-hint output")
    ap.add_argument("--keep-no-hint", type=float, default=0.0, metavar="W",
                    help="--train-only all: samples without a hint learn the starting network's log depth "
                         "(weight W on the squared difference) instead of the ground truth; 0 = off (see above)")
    ap.add_argument("--self-hints", type=float, default=0.0, metavar="SHARE",
                    help="with --keep-no-hint: give that share of the no-hint samples the teacher's own no-hint "
                         "depth as a hint (confidence log-uniform in 0.02-0.6), still learning that same depth: "
                         "a hint that repeats the prediction must not move it; 0 = off (self_hinted)")
    ap.add_argument("--teacher-exact-poses", action="store_true",
                    help="with --keep-no-hint and --pose-noise: the held network sees the true source poses, the "
                         "trainee the perturbed ones, so the trainee learns to predict from poses a little off what "
                         "the held network predicts from exact ones (teacher_no_hint)")
    ap.add_argument("--log-every", type=int, default=25)
    ap.add_argument("--ckpt-minutes", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = all cores)")
    ap.add_argument("--loader-workers", type=int, default=0,
                    help="processes that assemble the training batches ahead of the optimiser (0: in line; "
                         "a GPU needs several, see models/device_train.sh); the batches are the same")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--autocast", choices=AUTOCAST, default="none",
                    help="bf16: the training forward passes in bfloat16 autocast (sweep geometry, depth heads and "
                         "losses fp32; validation, hints and export fp32); README 'Training' has its speed and quality")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        hint_mix = np.array([float(x) for x in a.hint_mix.split(",")])
    except ValueError:
        hint_mix = np.zeros(0)
    if hint_mix.shape != (3,) or (hint_mix < 0).any() or hint_mix.sum() <= 0:
        raise SystemExit(f"--hint-mix: want three non-negative probabilities 'none,full,partial', got {a.hint_mix!r}")
    real_val_modes = [m for m in a.real_val_modes.split(",") if m]
    bad = sorted(set(real_val_modes) - {"no-hint", "incremental", "revisit", "offline"})
    if bad or not real_val_modes:
        raise SystemExit(f"--real-val-modes: unknown mode(s) {bad or a.real_val_modes!r}")
    scale_range = _pair(a.scale_augment, "--scale-augment", "'LO,HI' with 0 < LO <= HI",
                        lambda lo, hi: 0 < lo <= hi < math.inf)
    pose_noise = _pair(a.pose_noise, "--pose-noise", "'DEG,M' (two numbers >= 0)",
                       lambda r, t: math.isfinite(r) and math.isfinite(t) and r >= 0 and t >= 0)
    baseline_noise = _pair(a.baseline_noise, "--baseline-noise", "'SHARE,MAX' with SHARE in [0, 1] and MAX >= 1",
                           lambda p, m: 0 <= p <= 1 and 1 <= m < math.inf)
    if not 0.0 <= a.truth_hints <= 1.0:
        raise SystemExit(f"--truth-hints: a share in [0, 1], got {a.truth_hints}")
    if a.keep_no_hint < 0 or not math.isfinite(a.keep_no_hint):
        raise SystemExit(f"--keep-no-hint: a weight >= 0, got {a.keep_no_hint}")
    if a.keep_no_hint and a.train_only != "all":
        raise SystemExit("--keep-no-hint is for --train-only all (the Hint MLP fine-tune has --keep-weight)")
    if not 0.0 <= a.self_hints <= 1.0:
        raise SystemExit(f"--self-hints: a share in [0, 1], got {a.self_hints}")
    if a.self_hints and not a.keep_no_hint:
        raise SystemExit("--self-hints needs --keep-no-hint (its target is the held network's no-hint depth)")
    if a.teacher_exact_poses and not (a.keep_no_hint and a.pose_noise):
        raise SystemExit("--teacher-exact-poses needs --keep-no-hint and --pose-noise (it gives the held network "
                         "the poses the trainee's are perturbed from)")
    if a.hints_from is not None and not a.hints_from.is_dir():
        raise SystemExit(f"--hints-from: {a.hints_from} is not a run folder")
    if not 0.0 <= a.ema < 1.0:
        raise SystemExit(f"--ema: a decay in [0, 1) (0 = off), got {a.ema}")

    if a.threads:
        torch.set_num_threads(a.threads)
    dev = torch.device(a.device)
    cfg = CONFIGS[a.config]
    a.out.mkdir(parents=True, exist_ok=True)
    logf = open(a.out / "train.log", "a")

    def log(msg):
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        logf.write(line + "\n")
        logf.flush()

    torch.manual_seed(a.seed)
    net = DoubleTake(cfg).to(dev)
    hint_only = a.train_only == "hint-mlp"
    for p in net.parameters():
        p.requires_grad_(not hint_only)
    for p in net.hint_mlp.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=a.lr, weight_decay=1e-4)
    state = {"step": 0, "epoch": 0, "pos": 0, "hints": None, "samples_seen": 0, "train_seconds": 0.0}
    # the average of the weights and buffers (torch's own EMA); its first update copies the network
    ema = AveragedModel(net, multi_avg_fn=get_ema_multi_avg_fn(a.ema), use_buffers=True) if a.ema else None
    ck = a.out / CKPT
    if ck.is_file():
        saved = torch.load(ck, map_location=dev, weights_only=False)
        if saved["config"] != cfg.name:
            raise SystemExit(f"{ck} is a '{saved['config']}' run, not '{cfg.name}'")
        net.load_state_dict(saved["net"])
        state = saved["state"]
        if state.get("train_only", "all") == a.train_only:
            opt.load_state_dict(saved["opt"])
        else:
            # another parameter set from here on: a fresh optimiser, warmed up again
            log(f"training {a.train_only} from step {state['step']} (was {state.get('train_only', 'all')}): "
                f"fresh optimiser, {a.warmup}-step warm-up")
            state.update(warm_from=state["step"], warmup=a.warmup, pos=0, validate_start=True)
            state.pop("hint_mlp_anchor", None)      # a new fine-tune holds the weights it starts from
        log(f"resumed {ck} at step {state['step']}")
        if ema is not None and saved.get("ema_decay") == a.ema:
            ema.load_state_dict(saved["ema"])
        elif ema is not None or "ema" in saved:      # a new average (its first update copies the network)
            state.pop("ema_from", None)
            log("weight average: " + (f"decay {a.ema} from here on" if ema is not None else "no longer kept")
                + f" (the checkpoint's: {saved.get('ema_decay', 'none')})")
    state["train_only"] = a.train_only
    keep_anchor = None
    if hint_only:
        if state["hints"] is None and a.hint_from > state["step"]:
            raise SystemExit(f"--train-only hint-mlp needs hints: give --hint-from {state['step']} or lower "
                             f"(the run is at step {state['step']})")
        # the Hint MLP as it was when this mode started: its no-hint output is held there
        state.setdefault("hint_mlp_anchor", {k: v.detach().clone() for k, v in net.hint_mlp.state_dict().items()})
        keep_anchor = copy.deepcopy(net.hint_mlp)
        keep_anchor.load_state_dict(state["hint_mlp_anchor"])
        keep_anchor.requires_grad_(False)
        hint_io = {}
        net.hint_mlp.register_forward_hook(lambda m, inp, out: hint_io.update(x=inp[0], y=out))
    teacher = None
    if a.keep_no_hint:
        # the network as it was when this mode started, kept beside the run: the no-hint target
        if "keep_from" not in state:
            # a new objective: the momentum of the last one would go on pulling towards the ground truth
            opt = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=a.lr, weight_decay=1e-4)
            state.update(keep_from=state["step"], warm_from=state["step"], warmup=a.warmup)
            log(f"--keep-no-hint from step {state['step']}: fresh optimiser, {a.warmup}-step warm-up")
        tp = a.out / f"keep_teacher_step{state['keep_from']}.pt"
        if not tp.is_file():
            save_ckpt(tp, {"net": net.state_dict()})
        teacher = DoubleTake(cfg).to(dev)
        teacher.load_state_dict(torch.load(tp, map_location=dev, weights_only=False)["net"])
        teacher.eval().requires_grad_(False)
        log(f"--keep-no-hint {a.keep_no_hint}: no-hint samples learn the step-{state['keep_from']} network ({tp.name})")
    elif "keep_from" in state:
        log(f"--keep-no-hint off: no longer holding the step-{state.pop('keep_from')} network's no-hint depth")

    def train_mode():
        """Frozen parts stay in eval mode (their norms use the running statistics). Why
        `--freeze-norms`: the image encoder's BatchNorms see batches of 4 frames, and on
        2026-12-17 a restart from the shipped model gained on the synthetic rooms in 222 steps
        (.089 -> .062) while it lost on 14 of the 15 7-Scenes keyframes (.187 -> .247). With frozen norms
        the loss was about as large (.235), so it is off by default (README)."""
        if hint_only:
            net.eval()
            return
        net.train()
        if a.freeze_norms:
            for m in net.modules():
                if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                    m.eval()

    if a.real_val is not None:
        from edge_app.datasets import open_sequence
        try:
            open_sequence(a.real_val)          # a wrong path fails now, not at the first validation
        except ValueError as e:
            raise SystemExit(f"--real-val: {e}") from None
    train_seqs = load_split(a.data, "train", cfg.image_wh, log)
    n_synth = len(train_seqs)
    for p in a.extra:
        train_seqs.append(load_sequence(p, cfg.image_wh))
        log(f"extra: {p} ({len(train_seqs[-1])} frames)")
    val_seqs = load_split(a.data, "val", cfg.image_wh, log)
    train = TrainSet(train_seqs, cfg.sources, augment=True, seed=a.seed, camera_augment=a.camera_augment,
                     truth_hint_p=a.truth_hints, scale_range=scale_range, pose_noise=pose_noise,
                     baseline_noise=baseline_noise)
    val_all = TrainSet(val_seqs, cfg.sources, augment=False)
    pick = np.linspace(0, len(val_all) - 1, min(a.val_samples, len(val_all))).astype(int)
    val = TrainSet(val_seqs, cfg.sources, augment=False, samples=[val_all.items[i] for i in pick])
    log(f"{len(train)} training samples, {len(val)} validation samples; config {cfg.name}, "
        f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters, device {dev}")

    t_start = time.perf_counter()
    deadline = t_start + a.hours * 3600

    def attach_hints(refresh: bool = False) -> bool:
        """Hints for every sequence from the network as it was when the hint stage started
        (its predictions are cached per sequence, so a chunk that runs out of time resumes).
        `--hints-from` serves the stage's first hints only: a refresh (`refresh`) is made from
        the network of then, which the other run never had."""
        from .hints import hints_for_sequences
        hdir = a.out / f"hints_step{state['hints']}"
        if a.hints_from is not None and not hdir.exists() and not refresh:
            reuse_hints(a.hints_from, state["hints"], a.out, net, log)
        if not hints_for_sequences(net_at_hint_start(), hinted_seqs(), hdir, dev, log=log, deadline=deadline):
            return False
        train.hint_mix = hint_mix / hint_mix.sum()
        if hint_only:       # the Hint MLP learns only where there are hints
            train.items = [it for it in train.items if train.seqs[it[0]].hints]
            log(f"--train-only hint-mlp: {len(train.items)} training samples of sequences with hints")
        return True

    def hinted_seqs() -> list:
        synth = train_seqs[:n_synth]
        if a.hint_scenes and a.hint_scenes < n_synth:
            synth = [synth[int(i)] for i in np.linspace(0, n_synth - 1, a.hint_scenes).round()]
        return synth + train_seqs[n_synth:] + val_seqs

    def net_at_hint_start():
        """The network that makes the hints: a copy saved when the stage starts, so hints made
        across several chunks all come from the same weights."""
        p = a.out / f"hints_step{state['hints']}_net.pt"
        if not p.is_file():
            save_ckpt(p, {"net": net.state_dict()})
        n = DoubleTake(cfg).to(dev)
        n.load_state_dict(torch.load(p, map_location=dev, weights_only=False)["net"])
        return n

    hints_ready = state["hints"] is None or attach_hints()

    def run_validation():
        t0 = time.perf_counter()
        res = {}
        scored_ema = state.get("ema_from") is not None        # the average exists once it has had a step
        for prefix, n in [("", net)] + ([("ema_", ema.module)] if scored_ema else []):
            r = validate(n, val, dev, a.batch)           # leaves the network in the mode it found
            if a.real_val is not None:
                r.update(real_validation(n, a.real_val, train_seqs[:min(n_synth, CALIB_SCENES)], a.real_val_frames,
                                         real_val_modes))
            res.update({prefix + k: v for k, v in r.items()})
        rec = {"step": state["step"], "samples_seen": state["samples_seen"], "time": time.time(),
               "hint_stage": state["hints"] is not None, "train_only": a.train_only, **res,
               **({"ema_decay": a.ema, "ema_from": state["ema_from"]} if scored_ema else {}),
               "hint_mlp": hint_mlp_summary(layers_from_state_dict(
                   {k: v for k, v in net.state_dict().items() if k.startswith("hint_mlp.")}))}
        with open(a.out / "val.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        log("validation " + " | ".join(f"{k}: " + " ".join(f"{m} {v:.4f}" for m, v in r.items())
                                       for k, r in res.items()) + f" ({time.perf_counter() - t0:.0f} s)")

    if hints_ready and state.pop("validate_start", False):
        run_validation()        # the starting point of a fine-tune, scored like every later step

    t_ckpt = t_start
    t_rate, n_rate = time.perf_counter(), 0
    sum_parts: dict = {}

    def checkpoint(tag=""):
        state["train_seconds"] += time.perf_counter() - checkpoint.t
        checkpoint.t = time.perf_counter()
        extra = {"ema": ema.state_dict(), "ema_decay": a.ema} if ema is not None else {}
        save_ckpt(ck, {"config": cfg.name, "net": net.state_dict(), "opt": opt.state_dict(), "state": state,
                       "args": {k: str(v) for k, v in vars(a).items()}, **extra})
        log(f"checkpoint {ck} at step {state['step']}{tag}")
    checkpoint.t = time.perf_counter()

    stop = StopRequest(log)
    with stop:
        train_mode()
        batches = None                                      # this epoch's batches from state["pos"] on
        while state["step"] < a.steps and hints_ready:
            if time.perf_counter() > deadline:
                log(f"time limit of {a.hours} h reached")
                break
            if stop.signum is not None:
                break
            stale = (state["hints"] is not None and a.hint_refresh_every > 0
                     and state["step"] - state["hints"] >= a.hint_refresh_every)
            if (state["hints"] is None and state["step"] >= a.hint_from) or stale:
                state["hints"] = state["step"]
                checkpoint(" (hints refreshed)" if stale else " (hint stage starts)")
                hints_ready = attach_hints(refresh=stale)
                batches = None                              # the samples change: a new loader
                if not hints_ready:
                    break
            if batches is None:
                train.epoch = state["epoch"]
                batches = _epoch_batches(train, a.seed, state["epoch"], state["pos"], a.batch, a.loader_workers,
                                         dev.type == "cuda")
            b = next(batches, None)
            if b is None:
                state["epoch"] += 1
                state["pos"] = 0
                batches = None
                continue
            b = _batch_to(b, dev)
            target = None
            if a.self_hints:
                b, target = self_hinted(b, teacher, a.self_hints, np.random.default_rng([a.seed, state["step"]]),
                                        a.autocast, a.teacher_exact_poses)
            outs = forward(net, b, a.autocast)
            if teacher is None:
                loss, parts = total_loss(outs[::-1], b["gt"], b["K_out"], b["world_T_cur"], b["src_gt"],
                                         b["world_T_src"])
            else:
                loss, parts = held_no_hint_loss(outs, b, teacher, a.keep_no_hint, target, a.autocast,
                                                a.teacher_exact_poses)
                if a.self_hints:        # logged, so that a run shows its self-hinted share
                    none = torch.as_tensor(b["hint_kind"]) == HINT_NONE
                    parts["self_hinted"] = float((b["hint_conf"].flatten(1).amax(1).cpu() > 0)[none].float().sum()) / a.batch
            if hint_only:
                x = hint_io["x"]
                none = (x[:, 1:2] < 0).to(x.dtype)               # |hint - plane| is -1 where there is no hint
                keep = (((hint_io["y"] - keep_anchor(x)) ** 2) * none).sum() / none.sum().clamp(min=1.0)
                parts["keep"] = float(keep.detach())
                loss = loss + a.keep_weight * keep
            if not torch.isfinite(loss):
                # one bad batch (e.g. a degenerate view) must not end a chunk: skip it, but stop when
                # it keeps happening (the weights have diverged; the last checkpoint is kept)
                state["pos"] += a.batch
                bad_run = state.get("bad_run", 0) + 1
                state["bad_run"], state["skipped_batches"] = bad_run, state.get("skipped_batches", 0) + 1
                log(f"step {state['step']}: loss not finite ({parts}), batch skipped ({bad_run} in a row)")
                if bad_run >= 20:
                    raise SystemExit("20 non-finite losses in a row: training diverged; not checkpointing")
                continue
            state["bad_run"] = 0
            for g in opt.param_groups:
                # warm-up from the start, or again from a restart without optimiser state (models.recover)
                g["lr"] = a.lr * min(1.0, (state["step"] - state.get("warm_from", 0) + 1)
                                     / state.get("warmup", a.warmup))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_([p for p in net.parameters() if p.requires_grad], 10.0)
            opt.step()
            state["step"] += 1
            if ema is not None:
                ema.update_parameters(net)
                state.setdefault("ema_from", state["step"])
            state["pos"] += a.batch
            state["samples_seen"] += a.batch
            n_rate += a.batch
            # (sum, steps) per part: with --keep-no-hint a batch without hinted samples has no
            # ground-truth parts, and those must be averaged over the steps that had them
            for k, v in {**parts, "total": float(loss.detach())}.items():
                acc, n = sum_parts.get(k, (0.0, 0))
                sum_parts[k] = (acc + v, n + 1)
            if state["step"] % a.log_every == 0:
                dt = time.perf_counter() - t_rate
                steps_s = n_rate / a.batch / dt
                left = min(a.steps - state["step"], (a.hours * 3600 - (time.perf_counter() - t_start)) * steps_s)
                avg = " ".join(f"{k} {acc / n:.4f}" for k, (acc, n) in sum_parts.items())
                log(f"step {state['step']}/{a.steps} epoch {state['epoch']} | {avg} | {steps_s:.2f} steps/s "
                    f"{n_rate / dt:.2f} samples/s | chunk ETA {left / max(steps_s, 1e-9) / 60:.0f} min")
                t_rate, n_rate, sum_parts = time.perf_counter(), 0, {}
            if state["step"] % a.val_every == 0:
                run_validation()
                t_rate, n_rate, sum_parts = time.perf_counter(), 0, {}
            if time.perf_counter() - t_ckpt > a.ckpt_minutes * 60:
                checkpoint()
                t_ckpt = time.perf_counter()
    checkpoint(" (end of chunk)" if stop.signum is None else " (stopped)")
    return stop.exit_code


if __name__ == "__main__":
    sys.exit(main())
