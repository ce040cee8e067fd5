"""The hint probe (`edge_app.hint_probe`, `edge-app eval hints`, issue 4): how a model responds to
hints of known quality, on a rendered room the shipped model never trained on, int8, through
onnxruntime alone."""
import json
import subprocess
import sys

import pytest

from tests.conftest import render_room
from edge_app.depth_model import DepthModel
from edge_app.hint_probe import case_names, probe_hints


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A room outside the training and validation seeds."""
    return render_room(tmp_path_factory, 27182)


@pytest.fixture(scope="module")
def probe(room):
    return probe_hints(room, DepthModel(precision="int8"), wrong_scale=1.25, confidences=(0.05, 0.5), flat=True,
                       pose_scale=1.3)


def test_probe_predicts_the_keyframes_the_pipeline_predicts(room, probe):
    """Its no-hint case is the pipeline's no-hint run: same keyframes, sources and model."""
    from edge_app.model_eval import evaluate_modes
    run = evaluate_modes(room, DepthModel(precision="int8"), ["no-hint"])[0]["mean"]
    c = probe["cases"]
    assert list(c) == case_names((0.05, 0.5), flat=True, pose_scale=1.3) and probe["keyframes"] == run["frames"] >= 5
    assert abs(c["no hint"]["abs_rel"] - run["abs_rel"]) < 1e-4      # float noise only


def test_hints_reach_the_model(probe):
    """A hint 25 % too near at high confidence gives nearer depth than one 25 % too far. (Whether
    a model *uses* hints well is what the probe measures: next test and README.)"""
    c = probe["cases"]
    assert c["near @ 0.5"]["scale_pred_over_gt"] < c["far @ 0.5"]["scale_pred_over_gt"]
    assert set(probe["wrong"]) == {0.05, 0.5}
    assert probe["wrong"][0.5] == pytest.approx(0.5 * (c["far @ 0.5"]["abs_rel"] + c["near @ 0.5"]["abs_rel"]))


def test_a_hint_that_repeats_the_prediction_is_scored_and_its_shift_measured(room, probe):
    """The "own" cases: each keyframe hinted with its own no-hint depth, on the same keyframes.
    "own_shift" is the median ratio of that depth to the no-hint depth, here recomputed for the
    first keyframe's, and it moves the depth less than a hint 25 % too near does. (The shipped
    model moves x 0.98 on rendered rooms and on the 7-Scenes dev frames; README "A hint that
    repeats the prediction".)"""
    import numpy as np
    from edge_app.hint_probe import keyframes_with_sources
    c = probe["cases"]
    assert c["own @ 0.05"]["frames"] == c["own @ 0.5"]["frames"] == c["no hint"]["frames"]
    assert set(probe["own_shift"]) == {0.05, 0.5}
    near = c["near @ 0.5"]["scale_pred_over_gt"] / c["no hint"]["scale_pred_over_gt"]
    assert abs(np.log(probe["own_shift"][0.5])) < abs(np.log(near))
    model = DepthModel(precision="int8")
    f, prep, feats, T, sf, sp = next(keyframes_with_sources(room, model))
    own = model.predict(prep, feats, sf, T, sp, None, None)
    hinted = model.predict(prep, feats, sf, T, sp, own, np.full_like(own, 0.5))
    one = probe_hints(room, model, confidences=(0.5,), frames=f.frame_id + 1)
    assert one["keyframes"] == 1
    assert one["own_shift"][0.5] == pytest.approx(float(np.median(hinted[own > 0] / own[own > 0])), rel=1e-6)


def test_the_shipped_model_shows_the_hint_effect_issue_4_asks_for(probe):
    """Issue 4: a correct hint lowers the error (at both confidences), and a wrong hint hurts less
    at low confidence than at high. On this room (27182, fixed before the model was chosen) the
    shipped model (2026-12-25, run N's weight average) does both: correct .0748 / .0754 against
    .0853 without a hint, wrong .0794 at 0.05 against .0819 at 0.5 (int8, AMD EPYC); the
    step-3978 model fails at 0.5 (correct .0899 against .0895). Over the five unseen rooms of
    `eval hints --rooms` (rendered like validation rooms, so 27182 differs from this render) it
    does in 4/5 and 3/5 rooms (correct at 0.05 / 0.5) and 5/5 (wrong); the step-3978 model in
    2/5, 0/5 and 5/5 (README)."""
    from edge_app.hint_probe import hint_effect
    assert hint_effect(probe) == {"correct_lowers": {0.05: True, 0.5: True}, "wrong_less_at_low": True,
                                  "hint_mends_poses": {0.05: True, 0.5: True}}


def test_a_correct_hint_takes_back_a_fifth_of_what_off_scale_poses_add(probe):
    """With the sources' baselines x and ÷ 1.3, the correct hint at confidence 0.5 removes at least
    a fifth of the error the poses add: what `--baseline-noise` trained into the shipped model
    (this room: 32 %, the step-3978 model 11 %; the five rooms of `eval hints --rooms`: 22-36 %
    against 5-13 %)."""
    base, off = probe["cases"]["no hint"]["abs_rel"], probe["off_scale"]
    assert (off["none"] - off["correct"][0.5]) / (off["none"] - base) > 0.2


def test_flat_matching_loses_what_matching_gives(probe):
    """With the frame itself as every source, all planes match equally: on a rendered room, where
    real matching works, the error rises above the no-hint case's (by a quarter at least), on the
    same keyframes."""
    c = probe["cases"]
    assert c["flat matching"]["frames"] == c["no hint"]["frames"]
    assert c["flat matching"]["abs_rel"] > 1.25 * c["no hint"]["abs_rel"]     # step-3978 model: 1.51x (photo textures), 1.72x (procedural)


def test_off_scale_poses_move_the_depth_their_way(probe):
    """`pose_scale`: with the sources' baselines 1.3x too long the depth comes out farther, 1.3x
    too short nearer, and the error rises on both sides, on the same keyframes (on a rendered
    room the shipped model follows its cost volume); "off_scale" holds the means of the two."""
    c, none = probe["cases"], probe["cases"]["no hint"]
    far, near = c["poses x1.3"], c["poses ÷1.3"]
    assert far["frames"] == near["frames"] == none["frames"]
    # `eval hints --rooms --pose-scale 1.3`, its render of room 27182, int8, 2026-12-25: shipped scale
    # 0.938 -> 1.131 / 0.750, Abs Rel .0836 -> .156 / .246; step-3978 model 0.933 -> 1.126 / 0.745,
    # .0875 -> .157 / .253
    assert far["scale_pred_over_gt"] > 1.08 * none["scale_pred_over_gt"]
    assert near["scale_pred_over_gt"] < none["scale_pred_over_gt"] / 1.08
    assert min(far["abs_rel"], near["abs_rel"]) > none["abs_rel"]
    off = probe["off_scale"]
    assert off["none"] == pytest.approx(0.5 * (far["abs_rel"] + near["abs_rel"]))
    assert off["correct"][0.5] == pytest.approx(0.5 * (c["poses x1.3 + correct @ 0.5"]["abs_rel"]
                                                       + c["poses ÷1.3 + correct @ 0.5"]["abs_rel"]))
    from edge_app.hint_probe import hint_effect
    assert hint_effect(probe)["hint_mends_poses"] == {k: off["correct"][k] < off["none"] for k in (0.05, 0.5)}


def test_bad_probe_settings_name_the_problem(room):
    model = DepthModel(precision="int8")
    with pytest.raises(ValueError, match="wrong_scale"):
        probe_hints(room, model, wrong_scale=0.0)
    with pytest.raises(ValueError, match="confidences"):
        probe_hints(room, model, confidences=(0.5, 2.0))
    with pytest.raises(ValueError, match="pose_scale"):
        probe_hints(room, model, pose_scale=0.8)


def test_cli_prints_the_table_and_writes_json(room, tmp_path):
    out = tmp_path / "probe.json"
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "eval", "hints", "--dataset", str(room.path),
                        "--frames", "16", "--flat", "--pose-scale", "1.3", "--json", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "correct @ 0.5" in r.stdout and "vs none" in r.stdout and "flat matching" in r.stdout
    assert "poses ÷1.3 + correct @ 0.05" in r.stdout and "takes back" in r.stdout
    res = json.loads(out.read_text())
    assert res["cases"]["no hint"]["frames"] == res["keyframes"] >= 1


def test_eval_int8_compares_the_shipped_precisions_on_this_cpu(room, tmp_path):
    """`eval int8`: per keyframe, how far int8 depth is from fp32 depth (each with its own
    features, as at run time); small for the shipped files (7-bit weights: no saturation on any
    x86 CPU), with the machine it ran on."""
    out = tmp_path / "p.json"
    r = subprocess.run([sys.executable, "-m", "edge_app.cli", "eval", "int8", "--dataset", str(room.path),
                        "--json", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "mean |log int8 - log fp32|" in r.stdout and "machine: " in r.stdout
    res = json.loads(out.read_text())
    assert res["keyframes"] == len(res["per_keyframe"]) >= 5
    assert abs(res["mean_dlog"]) <= res["mean_abs_dlog"]
    assert res["worst"]["mean_abs_dlog"] == max(k["mean_abs_dlog"] for k in res["per_keyframe"])
    # measured 2026-12-17 (AMD EPYC, AVX2): .0068, worst keyframe .0115; the 8-bit files of
    # 2026-12-14 gave .0100, worst .0253 here
    assert 0 < res["mean_abs_dlog"] < 0.012 and res["worst"]["mean_abs_dlog"] < 0.02
