"""models.hint_response: what a Hint MLP reads from a hint, from its weights (score weight and
pull), read from a network, an exported graph or a checkpoint; and the matching scores the
shipped predict graph computes on a rendered room."""
import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is the `train` extra; `make test` installs it")

from models.hint_response import (evaluate, layers_from_checkpoint, layers_from_onnx,  # noqa: E402
                                  layers_from_state_dict, response, score_spread)
from models.network import CONFIGS, DoubleTake  # noqa: E402
from tests.conftest import render_room  # noqa: E402


def _net(seed=3):
    torch.manual_seed(seed)
    return DoubleTake(CONFIGS["edge"]).eval()


def _layers(net):
    return layers_from_state_dict({k: v for k, v in net.state_dict().items() if k.startswith("hint_mlp.")})


def test_numpy_evaluation_is_the_networks_hint_mlp():
    net = _net()
    x = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32)
    x[:50, 1], x[:50, 2] = -1.0, 0.0                               # no-hint rows
    with torch.no_grad():
        ref = net.hint_mlp(torch.from_numpy(x)[:, :, None, None, None])[:, 0, 0, 0, 0].numpy()
    assert np.allclose(evaluate(_layers(net), x), ref, atol=1e-5)


def _linear_hint_mlp(a, b, e):
    """A Hint MLP that computes a*score + b*|hint - plane| + e*confidence exactly while its
    inputs are > -10 (every hidden unit stays positive, so LeakyReLU is the identity)."""
    net = _net()
    with torch.no_grad():
        for m in net.hint_mlp:
            if isinstance(m, torch.nn.Conv3d):
                m.weight.zero_()
                m.bias.zero_()
        l0, l2, l4 = net.hint_mlp[0], net.hint_mlp[2], net.hint_mlp[4]
        for i in range(3):
            l0.weight[i, i] = 1.0
            l0.bias[i] = 10.0
        l2.weight[:, :, 0, 0, 0] = torch.eye(12)
        l4.weight[0, :3, 0, 0, 0] = torch.tensor([a, b, e])
        l4.bias[0] = -10.0 * (a + b + e)
    return _layers(net)


def test_a_linear_hint_mlp_reads_as_its_coefficients():
    res = response(_linear_hint_mlp(-0.5, 0.3, 0.1), confidences=(0.05, 0.5, 1.0), misses_m=(0.25, 1.0))
    assert res["no_hint_slope"] == pytest.approx(-0.5)
    for r in res["rows"]:
        assert r["score_weight"] == pytest.approx(1.0)                 # the score counts as without a hint
        assert r["pull"] == pytest.approx({0.25: 0.3 * 0.25 / 0.5, 1.0: 0.3 / 0.5})
    ignores = response(_linear_hint_mlp(-0.5, 0.0, 0.2))
    assert all(v == pytest.approx(0.0, abs=1e-9) for r in ignores["rows"] for v in r["pull"].values())
    with pytest.raises(ValueError, match="ignores the matching score"):
        response(_linear_hint_mlp(0.0, 0.3, 0.1))


def test_reads_the_same_weights_from_an_export_and_a_checkpoint(tmp_path):
    from models.export import export
    net = _net(7)
    paths = export(net, tmp_path / "m")
    want = _layers(net)
    got = layers_from_onnx(paths["predict"])
    assert all(np.allclose(w, w2) and np.allclose(b, b2) for (w, b), (w2, b2) in zip(got, want))
    torch.save({"net": net.state_dict(), "state": {"step": 1}}, tmp_path / "last.pt")
    got = layers_from_checkpoint(tmp_path / "last.pt")
    assert all(np.array_equal(w, w2) and np.array_equal(b, b2) for (w, b), (w2, b2) in zip(got, want))
    with pytest.raises(ValueError, match="no Hint MLP layer"):
        layers_from_onnx(paths["encoder"])


def test_cli_on_the_shipped_model_prints_the_table_and_writes_what_it_computed(tmp_path):
    from edge_app.depth_model import DEFAULT_MODEL_DIR
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "models.hint_response", "--confidences", "0.05,0.5",
                        "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "score weight" in r.stdout and "pull 0.5 m" in r.stdout
    res = json.loads(out.read_text())
    want = response(layers_from_onnx(DEFAULT_MODEL_DIR / "predict.fp32.onnx"), confidences=(0.05, 0.5))
    assert [row["score_weight"] for row in res["rows"]] == pytest.approx([row["score_weight"] for row in want["rows"]])
    assert res["rows"][1]["pull"]["0.5"] == pytest.approx(want["rows"][1]["pull"][0.5])
    bad = subprocess.run([sys.executable, "-m", "models.hint_response", "--onnx", str(tmp_path / "none.onnx")],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no such file" in bad.stderr


def test_matching_scores_of_the_shipped_model_on_an_unseen_room(tmp_path_factory):
    """The scores the Hint MLP receives: spread over the planes, and the plane at the ground
    truth above the pixel's median: a higher score is a better match, the convention the
    README's reading of the Hint MLP rests on. (Measured: lead .75 of a spread of 2.85 with the
    textures of ../shared/data, .66 of 2.79 with the generator's own.)"""
    room = render_room(tmp_path_factory, 27182)
    sc = score_spread(room.path)
    assert sc["keyframes"] >= 5
    assert sc["spread_p95_p5"] > sc["neighbour_step"] > 0
    assert sc["gt_plane_lead"] > 0.1 * sc["spread_p95_p5"]
