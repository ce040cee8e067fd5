"""Issue 4's "the shipped int8 model runs through onnxruntime alone (no torch installed)", and the
rule that `edge_app` never imports torch: in processes where `import torch` fails, every
`edge_app` module imports, and the CLI renders a room and runs it through the pipeline in
revisit mode (relocalisation included) with the shipped model."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

BLOCK = textwrap.dedent("""
    import sys
    sys.modules["torch"] = None     # any `import torch` now raises ImportError
""")


def _run(args, env, cwd):
    r = subprocess.run(args, env=env, cwd=cwd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    return r


def test_edge_app_needs_no_torch(tmp_path):
    site = tmp_path / "block"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCK)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site)] + ([os.environ["PYTHONPATH"]]
                                                                       if os.environ.get("PYTHONPATH") else []))}
    repo = Path(__file__).resolve().parents[1]
    check = textwrap.dedent("""
        import importlib, pkgutil, sys
        try:
            import torch
        except ImportError:
            pass
        else:
            raise SystemExit("torch was not blocked")
        import edge_app
        names = sorted(m.name for m in pkgutil.iter_modules(edge_app.__path__))
        for n in names:
            importlib.import_module("edge_app." + n)
        print(len(names))
    """)
    r = _run([sys.executable, "-c", check], env, repo)
    assert int(r.stdout.split()[-1]) >= 30
    cli = [sys.executable, "-m", "edge_app.cli"]
    room, maps = tmp_path / "room", tmp_path / "maps"
    _run(cli + ["sim", "scene", str(room), "--seed", "4243", "--frames", "40", "--size", "256x192", "-q"], env, repo)
    _run(cli + ["run", "-q", "--source", f"replay:{room}", "--mode", "incremental", "--location", "r",
                "--out", str(tmp_path / "a"), "--maps", str(maps)], env, repo)
    _run(cli + ["run", "-q", "--source", f"replay:{room}", "--mode", "revisit", "--location", "r",
                "--out", str(tmp_path / "b"), "--maps", str(maps)], env, repo)
    for out in ("a", "b"):
        t = json.loads((tmp_path / out / "timings.json").read_text())
        assert t["predicted"] >= 3 and t["model"].startswith("edge-int8")
        assert len(list((tmp_path / out / "depth").glob("*.png"))) == t["predicted"]
    assert "relocalisation" in json.loads((tmp_path / "b" / "timings.json").read_text())
