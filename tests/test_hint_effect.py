"""What the shipped model's Hint MLP does with a hint (issue 4): a correct hint lowers the error,
and a wrong hint hurts less when its confidence is low than when it is high.

Hints here come from the room's ground truth (resized to the output size), so the test asks only
about the network's use of a hint, not about the map: correct = the true depth, wrong = the true
depth 25 % too far. Scored on a room the model never trained on, with past sources chosen by the
runtime's DVMVS rule, as the pipeline does."""
import cv2
import numpy as np
import pytest

from edge_app.datasets import OwnSequence
from edge_app.depth_model import DepthModel
from edge_app.keyframes import choose_sources
from edge_app.metrics import depth_metrics


@pytest.fixture(scope="module")
def scored():
    """Abs Rel (mean over frames) of the shipped int8 model for each kind of hint."""
    from sim.scene import generate_scene
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        generate_scene(f"{tmp}/seq", seed=424242, frames=36, size_wh=(256, 192), fps=10, progress=False)
        seq = OwnSequence(f"{tmp}/seq")
        frames = [seq.read(i) for i in range(len(seq))]
    model = DepthModel(precision="int8")
    w, h = model.output_wh
    prepared = [model.prepare(f.rgb_hw3, f.K_33) for f in frames]
    feats = [model.encode(p) for p in prepared]
    kinds = {"none": None, "correct": (1.0, 1.0), "wrong_high_conf": (1.25, 1.0),
             "wrong_low_conf": (1.25, 0.1)}
    err = {k: [] for k in kinds}
    for i in range(12, len(frames), 3):
        src = choose_sources(frames[i].world_T_cam, [f.world_T_cam for f in frames[:i - 1]], model.sources)
        gt_out = cv2.resize(frames[i].depth_hw, (w, h), interpolation=cv2.INTER_NEAREST)
        for kind, spec in kinds.items():
            hint_d = hint_c = None
            if spec is not None:
                scale, conf = spec
                hint_d = (gt_out * scale).astype(np.float32)
                hint_c = np.where(gt_out > 0, np.float32(conf), np.float32(0))
            pred = model.predict(prepared[i], feats[i], [feats[j] for j in src], frames[i].world_T_cam,
                                 [frames[j].world_T_cam for j in src], hint_d, hint_c)
            err[kind].append(depth_metrics(frames[i].depth_hw, pred)["abs_rel"])
    return {k: float(np.mean(v)) for k, v in err.items()}


def test_a_correct_hint_lowers_the_error(scored):
    assert scored["correct"] < 0.9 * scored["none"], scored


def test_a_wrong_hint_hurts_less_at_low_confidence(scored):
    assert scored["wrong_low_conf"] < scored["wrong_high_conf"], scored
