"""The onnxruntime depth model: export + int8 packaging, torch parity through the host-side
geometry, the sha256 check, input checks, and the pipeline on a replayed sequence."""
import json
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is the `train` extra; `make test` installs it")
pytest.importorskip("onnx", reason="onnx is the `train` extra")

from tests.conftest import plane_frames  # noqa: E402
from edge_app.datasets import write_sequence  # noqa: E402
from edge_app.depth_model import DepthModel, ModelError  # noqa: E402
from models.data import TrainSet, load_sequence  # noqa: E402
from models.network import CONFIGS, DoubleTake  # noqa: E402
from models.package import build_model_folder  # noqa: E402


@pytest.fixture(scope="module")
def plane_seq(tmp_path_factory):
    d = tmp_path_factory.mktemp("plane") / "seq"
    write_sequence(plane_frames(n=12, size_wh=(256, 192), step_m=0.06), d, rgb_ext=".png")
    return d


@pytest.fixture(scope="module")
def packaged(tmp_path_factory, plane_seq):
    """A randomly initialised edge network packaged like the shipped model."""
    torch.manual_seed(11)
    net = DoubleTake(CONFIGS["edge"]).eval()
    out = tmp_path_factory.mktemp("model")
    seq = load_sequence(plane_seq)
    build_model_folder(net, out, [seq], calib_samples=6, training={"test": True})
    return net, out, seq


def test_manifest_lists_files_shapes_and_units(packaged):
    _, out, _ = packaged
    m = json.loads((out / "manifest.json").read_text())
    assert set(m["files"]) == {"fp32", "int8"}
    for prec in m["files"].values():
        for g in ("encoder", "predict"):
            assert (out / prec[g]["path"]).stat().st_size == prec[g]["bytes"] and len(prec[g]["sha256"]) == 64
    names = [i["name"] for i in m["io"]["predict"]["inputs"]]
    assert names[:3] == ["cur_rgb", "cur_feats", "src_feats"] and "hint_conf" in names
    assert m["io"]["predict"]["outputs"][0]["shape"] == [1, 1, 96, 128]
    assert "metres" in m["io"]["predict"]["outputs"][0]["meaning"]
    assert m["quantisation"]["activations"] == "uint8"


def test_fp32_onnx_matches_torch_with_host_geometry(packaged):
    """DepthModel (numpy geometry, onnxruntime) vs the torch network's forward, same sample:
    max |log depth| difference <= 1e-3, without and with a hint."""
    net, out, seq = packaged
    model = DepthModel(out, "fp32")
    ds = TrainSet([seq], 4, augment=False)
    s = ds[6]
    _, i, src = ds.items[6]
    rgb = seq.rgb
    prep = model.prepare(rgb[i], seq.K[i])
    assert np.allclose(prep.rgb_13hw[0], s["cur_rgb"].numpy(), atol=1e-5)
    feats = model.encode(prep)
    src_f = [model.encode(model.prepare(rgb[j], seq.K[j])) for j in src]
    hint = seq.depth[i] * 1.05
    conf = np.full_like(hint, 0.6)
    for hd, hc in ((None, None), (hint, conf)):
        got = np.log(model.predict(prep, feats, src_f, seq.poses[i], [seq.poses[j] for j in src], hd, hc))
        args = (s["cur_rgb"][None], s["src_rgb"][None], s["K"][None], s["world_T_cur"][None], s["world_T_src"][None])
        with torch.no_grad():
            if hd is None:
                ref = net(*args)[-1][0, 0].numpy()
            else:
                ref = net(*args, torch.from_numpy(hd)[None, None], torch.from_numpy(hc)[None, None])[-1][0, 0].numpy()
        assert got.shape == (96, 128)
        assert np.abs(got - ref).max() <= 1e-3


def test_int8_runs_and_stays_close_to_fp32(packaged):
    _, out, seq = packaged
    res = {}
    for prec in ("fp32", "int8"):
        model = DepthModel(out, prec)
        p = [model.prepare(seq.rgb[j], seq.K[j]) for j in (8, 7, 5, 3, 1)]
        f = [model.encode(x) for x in p]
        res[prec] = model.predict(p[0], f[0], f[1:], seq.poses[8], [seq.poses[j] for j in (7, 5, 3, 1)])
    assert np.all(np.isfinite(res["int8"])) and np.all(res["int8"] > 0)
    rel = np.abs(res["int8"] - res["fp32"]) / res["fp32"]
    assert np.median(rel) < 0.05


def test_spinning_threads_are_off_unless_asked_for_and_change_no_depth(packaged):
    """`DepthModel` turns onnxruntime's spin-waiting worker threads off in both sessions (a
    pipeline-speed choice, see its docstring); the depths do not depend on it."""
    _, out, seq = packaged
    res = {}
    for spin in (False, True):
        model = DepthModel(out, "fp32", spinning=spin)
        for sess in (model.encoder, model.predictor):
            assert sess.get_session_options().get_session_config_entry(
                "session.intra_op.allow_spinning") == ("1" if spin else "0")
        p = [model.prepare(seq.rgb[j], seq.K[j]) for j in (8, 7, 5, 3, 1)]
        f = [model.encode(x) for x in p]
        res[spin] = model.predict(p[0], f[0], f[1:], seq.poses[8], [seq.poses[j] for j in (7, 5, 3, 1)])
    assert np.allclose(res[False], res[True], rtol=1e-5)


def test_sha256_mismatch_and_bad_folders_are_refused(packaged, tmp_path):
    _, out, _ = packaged
    bad = tmp_path / "m"
    shutil.copytree(out, bad)
    p = bad / "predict.int8.onnx"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(ModelError, match="sha256 .* does not match"):
        DepthModel(bad, "int8")
    DepthModel(bad, "fp32")                 # the untouched precision still loads
    assert p.read_bytes() == bytes(data)    # and the bad file is left as it is
    (bad / "encoder.fp32.onnx").unlink()
    with pytest.raises(ModelError, match="missing"):
        DepthModel(bad, "fp32")
    with pytest.raises(ModelError, match="no manifest.json"):
        DepthModel(tmp_path, "fp32")
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        DepthModel(tmp_path, "fp32")


def test_wrong_inputs_name_the_problem(packaged):
    _, out, seq = packaged
    model = DepthModel(out, "fp32")
    p = model.prepare(seq.rgb[3], seq.K[3])
    f = model.encode(p)
    with pytest.raises(ValueError, match="takes 4 sources"):
        model.predict(p, f, [f, f], seq.poses[3], [seq.poses[1]] * 2)
    with pytest.raises(ValueError, match="hint depth must be 96x128"):
        model.predict(p, f, [f] * 4, seq.poses[3], [seq.poses[1]] * 4, np.zeros((192, 256), np.float32),
                      np.zeros((192, 256), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        model.prepare(seq.rgb[3].astype(np.float32), seq.K[3])


def test_pipeline_replays_a_sequence(packaged, plane_seq):
    """Keyframes by the DVMVS rule, the first one without sources, predictions at the output
    size fused into the map; the incremental hint covers the image once the map has weight."""
    from edge_app.datasets import open_sequence
    from edge_app.pipeline import DepthPipeline
    _, out, _ = packaged
    seq = open_sequence(plane_seq)
    model = DepthModel(out, "fp32")
    pipe = DepthPipeline(model, "incremental")
    kfs = [k for k in (pipe.process(seq.read(i)) for i in range(len(seq))) if k is not None]
    st = pipe.stats.summary()
    assert st["frames"] == 12 and st["keyframes"] == st["predicted"] + st["no_sources"] == len(kfs) + 1
    assert kfs and all(k.depth_hw.shape == (96, 128) and np.all(k.depth_hw > 0) for k in kfs)
    assert pipe.tsdf.num_blocks > 0
    assert {"encoder", "hint_render", "predict", "fusion"} <= set(st["stages_ms"])
