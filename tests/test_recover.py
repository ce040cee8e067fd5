"""models.recover: a network rebuilt from its exported fp32 graphs computes what the graphs
compute, its BatchNorms keep that in eval mode and stay close to it in train mode, the coarse
heads (not in the graphs) are fitted, and a graph of another configuration is refused."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is the `train` extra; `make test` installs it")

from models.data import TrainSet, load_sequence  # noqa: E402
from models.network import CONFIGS, DoubleTake, NetConfig  # noqa: E402


@pytest.fixture(scope="module")
def trained_like(tmp_path_factory):
    """A random edge network with non-trivial BatchNorm statistics (as after training), its
    export, and a few training batches of a small rendered room."""
    from models.export import export
    from models.train import _batch_to
    from sim.scene import generate_scene
    tmp = tmp_path_factory.mktemp("recover")
    generate_scene(tmp / "scene", seed=1003, frames=12, size_wh=(256, 192), fps=10, progress=False)
    torch.manual_seed(5)
    net = DoubleTake(CONFIGS["edge"])
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(n, generator=g) * 2 + 0.2)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)
    paths = export(net, tmp / "model")
    for name, p in paths.items():
        p.rename(p.with_name(f"{name}.fp32.onnx"))
    ds = TrainSet([load_sequence(tmp / "scene")], 4, augment=False)
    batches = [_batch_to(torch.utils.data.default_collate([ds[i], ds[i + 1]]), "cpu") for i in range(0, 6, 2)]
    return net, tmp / "model", batches


def test_recovered_network_reproduces_the_graphs(trained_like):
    from models.recover import calibrate_norms, graph_parity, load_from_onnx
    original, model_dir, batches = trained_like
    torch.manual_seed(99)                                # different initial weights
    net = DoubleTake(CONFIGS["edge"])
    missing = load_from_onnx(net, model_dir)
    assert missing == ["heads.0.weight", "heads.0.bias", "heads.1.weight", "heads.1.bias",
                       "heads.2.weight", "heads.2.bias"]
    parity = graph_parity(net, model_dir)
    assert parity["encoder"] < 1e-4 and parity["predict"] < 1e-4, parity
    # the matching MLP's first layer, split and folded by the export, is put back exactly
    assert torch.allclose(net.match_mlp[0].weight, original.match_mlp[0].weight, atol=1e-6)
    calibrate_norms(net, batches)
    parity = graph_parity(net, model_dir)
    assert parity["encoder"] < 1e-4 and parity["predict"] < 1e-4, parity
    # train mode (batch statistics) stays close to eval mode on data like the calibration's
    rgb = batches[0]["cur_rgb"]
    with torch.no_grad():
        f_eval = net.eval().matching(rgb)
        f_train = net.train().matching(rgb)
    net.eval()
    rel = float((f_train - f_eval).abs().mean() / f_eval.abs().mean())
    assert rel < 0.2, rel


def test_coarse_heads_are_fitted_and_the_finest_output_does_not_move(trained_like):
    from models.recover import fit_heads, load_from_onnx
    from models.train import forward
    _, model_dir, batches = trained_like
    net = DoubleTake(CONFIGS["edge"])
    load_from_onnx(net, model_dir)
    with torch.no_grad():
        finest = forward(net.eval(), batches[0])[-1].clone()
    losses = fit_heads(net, batches, steps=30, log=lambda *a: None)
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    with torch.no_grad():
        assert torch.equal(forward(net.eval(), batches[0])[-1], finest)


def test_graph_of_another_configuration_is_refused(trained_like):
    from models.recover import load_from_onnx
    _, model_dir, _ = trained_like
    other = NetConfig("other", (256, 192), sources=4, planes=32, stem_channels=16, match_hidden=32,
                      pyramid=(16, 24, 40, 80, 128), cv_channels=(48, 64, 96, 128), dec_channels=(96, 64, 48, 32))
    with pytest.raises(ValueError, match="does not match"):
        load_from_onnx(DoubleTake(other), model_dir)


def test_recover_cli_writes_a_resumable_checkpoint(trained_like, tmp_path):
    """The CLI writes last.pt at the manifest's step, with a warm-up restart, and the trainer
    resumes from it."""
    from models.recover import main
    from models.train import main as train_main
    from sim.scene import generate_scene
    _, model_dir, _ = trained_like
    import hashlib
    import shutil
    mdir = tmp_path / "model"
    shutil.copytree(model_dir, mdir)
    sha = hashlib.sha256((mdir / "predict.fp32.onnx").read_bytes()).hexdigest()
    (mdir / "manifest.json").write_text(json.dumps({
        "name": "edge", "config": {"name": "edge"}, "files": {"fp32": {"predict": {"sha256": sha}}},
        "training": {"steps": 7, "samples_seen": 28, "lr": "0.0002", "train_seconds": 10.0,
                     "validation": [{"step": 5, "no_hint": {"abs_rel": 0.5}}]}}))
    data = tmp_path / "synth"
    for seed in (1000, 9000):
        generate_scene(data / f"scene_{seed:05d}", seed=seed, frames=12, size_wh=(256, 192), fps=10, progress=False)
    (data / "splits.json").write_text(json.dumps({"train": [1000], "val": [9000]}))
    out = tmp_path / "run"
    assert main(["--model", str(mdir), "--data", str(data), "--out", str(out), "--batches", "2",
                 "--head-steps", "2"]) == 0
    ck = torch.load(out / "last.pt", weights_only=False)
    assert ck["state"]["step"] == 7 and ck["state"]["warm_from"] == 7
    assert ck["state"]["recovered_from"] == f"edge-fp32-{sha[:12]}"
    with pytest.raises(SystemExit, match="exists"):
        main(["--model", str(mdir), "--data", str(data), "--out", str(out)])
    assert train_main(["--data", str(data), "--out", str(out), "--batch", "2", "--steps", "8",
                       "--val-every", "100", "--threads", "2"]) == 0
    assert torch.load(out / "last.pt", weights_only=False)["state"]["step"] == 8
    assert json.loads((out / "val.jsonl").read_text().splitlines()[0])["step"] == 5
