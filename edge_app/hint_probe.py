"""Does a depth model read its hints, and does it weigh them by their confidence? (issue 4)

Every DVMVS keyframe (past-only sources, the runtime's rule) is predicted once without a hint
and then with hints of known quality: the ground truth itself ("correct") and the ground truth
`wrong_scale` times too far ("far") and too near ("near"), each at a low and a high constant
confidence, on every pixel with valid ground truth. Wrong hints go both ways because a model
that is biased one way on a dataset gains from a hint that is wrong the same way. The ground
truth is the dataset's depth, nearest-sampled at the model's output size; metrics are scored at
the ground truth's resolution as in `edge-app eval`.

A model that uses hints as the paper intends gets a lower error from a correct hint than from
none, and is hurt less by a wrong hint at low confidence than at high confidence. The map's
hints are not used here: their quality depends on the model's own earlier predictions, which is
what `edge-app eval model` measures.

The "own" cases give each keyframe its own no-hint prediction back as the hint, at each
confidence: a hint that says nothing the cost volume has not said. A model that reads hints
as evidence leaves its depth where it was; "own_shift" is the mean over keyframes of the
median ratio of that depth to the no-hint depth (no ground truth involved). Why: the model
shipped on 2026-12-25 moved 2-3 % nearer there, and on a dataset where a model is too far
(the 7-Scenes dev frames) that shift alone lowers the error, which a hinted mode then counts
as the hint's gain (README, "A hint that repeats the prediction").

With `flat=True` one more case, "flat matching", predicts each keyframe without a hint and with
the current frame itself as every source, at its own pose: every plane matches equally, so the
depth is what the network falls back on where matching says nothing (the reference against
which a hint, or a weak real match, moves it).

With `pose_scale=F`, cases with the sources' baselines (their positions relative to the
keyframe) F times too long and F times too short, without a hint and with the correct hint at
each confidence: matching then agrees with the truth times F (or ÷ F), and only the hint says
otherwise. That is what the 7-Scenes dev keyframes whose poses disagree with their images need
(README, "Do the dev frames agree with themselves?"), measured where the poses are otherwise
exact.
"""
from __future__ import annotations

from typing import Callable, Optional, Sequence

import numpy as np

from .depth_model import DepthModel
from .geometry import scale_baselines
from .keyframes import KeyframeBuffer, posed_frames
from .metrics import depth_metrics, mean_metrics, sample_at_size

# confidences within what training hints carry (TSDF weights: median 0.04-0.09, 95th
# percentile 0.4-0.54 on the training rooms)
DEFAULT_CONFIDENCES = (0.05, 0.5)


def _at_output(depth_hw: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    """Ground truth at the output size, 0 where not valid."""
    d = np.nan_to_num(sample_at_size(depth_hw, wh))
    return np.where(d > 0, d, 0).astype(np.float32)


FLAT = "flat matching"


def _scaled_names(pose_scale: float, confidences: Sequence[float]) -> list[tuple[str, float, Optional[float]]]:
    """(case name, baseline factor, correct hint's confidence or None) of the off-scale cases."""
    return [(f"poses {sign}{pose_scale:g}" + ("" if c is None else f" + correct @ {c:g}"), f, c)
            for sign, f in (("x", pose_scale), ("÷", 1.0 / pose_scale)) for c in (None, *confidences)]


def case_names(confidences: Sequence[float] = DEFAULT_CONFIDENCES, flat: bool = False,
               pose_scale: Optional[float] = None) -> list[str]:
    return (["no hint"] + [f"{kind} @ {c:g}" for kind in ("correct", "far", "near", "own") for c in confidences]
            + ([FLAT] if flat else [])
            + ([n for n, _, _ in _scaled_names(pose_scale, confidences)] if pose_scale else []))


def keyframes_with_sources(seq, model: DepthModel, frames: Optional[int] = None,
                           progress: Optional[Callable] = None, desc: str = "hint probe"):
    """Yield (frame, prepared, feats, world_T_cam, src_feats, src_poses) for every DVMVS keyframe
    of `seq` with ground-truth depth, with the sources the pipeline would give it (past only,
    the first keyframes padded with recent frames; frames without depth still count as
    keyframes and sources, as at run time)."""
    S = model.sources
    buf = KeyframeBuffer()
    for f, T in posed_frames(seq, buf, frames, progress, desc):
        is_kf = buf.is_keyframe(T)
        if not is_kf and not buf.needs_padding(S):
            continue
        prep = model.prepare(f.rgb_hw3, f.K_33)
        feats = model.encode(prep)
        if not is_kf:                       # pads the sources of the first keyframes, as at run time
            buf.pad(T, feats, S)
            continue
        sources = buf.take(f.frame_id, T, feats, S)
        if sources and f.depth_hw is not None:
            yield f, prep, feats, T, [x for _, x in sources], [p for p, _ in sources]


def probe_hints(seq, model: DepthModel, wrong_scale: float = 1.25,
                confidences: Sequence[float] = DEFAULT_CONFIDENCES, frames: Optional[int] = None,
                progress: Optional[Callable] = None, flat: bool = False,
                pose_scale: Optional[float] = None) -> dict:
    """{"cases": {name: mean metrics}, "wrong": {confidence: mean Abs Rel of far and near},
    "keyframes": n, ...} over the keyframes of `seq` (a
    dataset with ground-truth depth; the first `frames` frames if given). `progress` wraps the
    frame loop (e.g. tqdm). `flat` adds the "flat matching" case; `pose_scale` the off-scale
    cases and "off_scale": {"none": mean Abs Rel of x and ÷ without a hint, "correct":
    {confidence: the same with the correct hint}} (module docstring)."""
    if wrong_scale <= 0 or not np.isfinite(wrong_scale):
        raise ValueError(f"wrong_scale must be a positive factor, got {wrong_scale}")
    if pose_scale is not None and not (np.isfinite(pose_scale) and pose_scale > 1):
        raise ValueError(f"pose_scale must be a factor > 1, got {pose_scale}")
    if not confidences or any(not 0 < c <= 1 for c in confidences):
        raise ValueError(f"confidences must be in (0, 1], got {list(confidences)}")
    names = case_names(confidences, flat, pose_scale)
    per: dict[str, list] = {n: [] for n in names}
    shift: dict[float, list] = {c: [] for c in confidences}
    for f, prep, feats, T, src_feats, src_poses in keyframes_with_sources(seq, model, frames, progress):
        gt_out = _at_output(f.depth_hw, model.output_wh)
        has = (gt_out > 0).astype(np.float32)
        own = model.predict(prep, feats, src_feats, T, src_poses, None, None).astype(np.float32)
        hints = [(None, None)] + [(gt_out * s, has * np.float32(c))
                                  for s in (1.0, wrong_scale, 1.0 / wrong_scale) for c in confidences]
        hints += [(own, np.full_like(own, c)) for c in confidences]
        runs = [(src_feats, src_poses, hd, hc) for hd, hc in hints]
        if flat:
            runs.append(([feats] * len(src_feats), [T] * len(src_poses), None, None))
        for _, factor, c in _scaled_names(pose_scale, confidences) if pose_scale else []:
            runs.append((src_feats, list(scale_baselines(T, np.stack(src_poses), factor)),
                         *((None, None) if c is None else (gt_out, has * np.float32(c)))))
        preds = {}
        for name, (sf, sp, hd, hc) in zip(names, runs, strict=True):
            preds[name] = pred = own if name == "no hint" else model.predict(prep, feats, sf, T, sp, hd, hc)
            m = depth_metrics(f.depth_hw, pred)
            if m is not None:
                per[name].append(m)
            if name == "no hint":
                scored = m is not None          # the keyframes the cases are scored on
        if scored:
            ok = own > 0
            for c in confidences:
                shift[c].append(float(np.median(preds[f"own @ {c:g}"][ok] / own[ok])))
    if not per["no hint"]:
        raise ValueError("no keyframe with sources and valid ground truth to probe")
    cases = {k: mean_metrics(v) for k, v in per.items()}
    wrong = {c: 0.5 * (cases[f"far @ {c:g}"]["abs_rel"] + cases[f"near @ {c:g}"]["abs_rel"]) for c in confidences}
    out = {"cases": cases, "wrong": wrong, "own_shift": {c: float(np.mean(v)) for c, v in shift.items()},
           "keyframes": cases["no hint"]["frames"], "wrong_scale": wrong_scale,
           "confidences": list(confidences), "model": model.model_id}
    if pose_scale:
        def both(c):
            return float(np.mean([cases[n]["abs_rel"] for n, _, cc in _scaled_names(pose_scale, confidences) if cc == c]))
        out.update(pose_scale=pose_scale, off_scale={"none": both(None), "correct": {c: both(c) for c in confidences}})
    return out


def hint_effect(res: dict) -> dict:
    """What issue 4 asks of the Hint MLP, read from a `probe_hints` result: {"correct_lowers":
    {confidence: a correct hint gives a lower Abs Rel than no hint}, "wrong_less_at_low": a wrong
    hint gives a lower Abs Rel at the lowest confidence than at the highest (None with one
    confidence)}."""
    base = res["cases"]["no hint"]["abs_rel"]
    confs = res["confidences"]
    lo, hi = min(confs), max(confs)
    out = {"correct_lowers": {c: bool(res["cases"][f"correct @ {c:g}"]["abs_rel"] < base) for c in confs},
           "wrong_less_at_low": bool(res["wrong"][lo] < res["wrong"][hi]) if lo != hi else None}
    if "off_scale" in res:
        off = res["off_scale"]
        out["hint_mends_poses"] = {c: bool(off["correct"][c] < off["none"]) for c in confs}
    return out


def _taken_back(base: float, off: float, off_hinted: float) -> float:
    """The share of the Abs Rel that off-scale poses add which the correct hint removes (nan
    when the poses add nothing)."""
    return (off - off_hinted) / (off - base) if off > base else float("nan")


def format_probe_table(res: dict) -> str:
    """One row per case: Abs Rel, its change against no hint, δ<1.25, median scale."""
    base = res["cases"]["no hint"]["abs_rel"]
    w = max(16, *(len(n) for n in res["cases"]))
    head = f"{'hint':{w}s} {'Abs Rel':>8s} {'vs none':>8s} {'δ<1.25':>7s} {'scale':>6s}"
    lines = [f"hint response of {res['model']} on {res['keyframes']} keyframes "
             f"(far / near = ground truth x / ÷ {res['wrong_scale']:g})", head, "-" * len(head)]
    for name, m in res["cases"].items():
        lines.append(f"{name:{w}s} {m['abs_rel']:8.4f} {100 * (m['abs_rel'] / base - 1):+7.1f}% "
                     f"{m['a25']:7.2f} {m['scale_pred_over_gt']:6.3f}")
    for c, v in res["wrong"].items():
        lines.append(f"{'wrong @ ' + format(c, 'g'):{w}s} {v:8.4f} {100 * (v / base - 1):+7.1f}%   (mean of far and near)")
    if "own_shift" in res:
        lines.append("own = the keyframe's own no-hint depth as the hint; it moves that depth x "
                     + ", ".join(f"{v:.3f} at {c:g}" for c, v in res["own_shift"].items())
                     + " (median ratio; 1 = a hint that repeats the prediction changes nothing)")
    if "off_scale" in res:
        off = res["off_scale"]
        lines.append(f"{'poses off':{w}s} {off['none']:8.4f} {100 * (off['none'] / base - 1):+7.1f}%   "
                     f"(baselines x and ÷ {res['pose_scale']:g}, no hint)")
        for c, v in off["correct"].items():
            lines.append(f"{'off + hint @ ' + format(c, 'g'):{w}s} {v:8.4f} {100 * (v / base - 1):+7.1f}%   "
                         f"(the correct hint takes back {100 * _taken_back(base, off['none'], v):.0f} % of what the poses added)")
    e = hint_effect(res)
    lines.append("issue 4's hint effect: a correct hint lowers the error "
                 + ", ".join(f"at {c:g}: {'yes' if ok else 'no'}" for c, ok in e["correct_lowers"].items())
                 + ("" if e["wrong_less_at_low"] is None else
                    f"; a wrong hint hurts less at {min(res['confidences']):g} than at "
                    f"{max(res['confidences']):g}: {'yes' if e['wrong_less_at_low'] else 'no'}"))
    return "\n".join(lines)
