import numpy as np
import pytest
import torch
from cli_run import CliRunner

from placerec.cli.main import app
from placerec.data.camera import resolve_geometry
from placerec.data.manifest import read_manifest
from placerec.inference import onnx_backend
from placerec.inference.backends import run_model
from placerec.inference.embed import embed_manifest
from placerec.inference.options import EmbedOptions
from placerec.models.embedder import load_model, save_checkpoint

pytestmark = pytest.mark.skipif(not onnx_backend.available(), reason="onnxruntime not installed")


@pytest.mark.parametrize("name", ["resnet18", "efficientnet_lite0"])
def test_export_parity_under_1e4(tmp_path, name):
    m = load_model(name, input_size=64)
    path = onnx_backend.export_onnx(m, tmp_path / "m.onnx")
    assert onnx_backend.check_parity(m, path, n=3) < 1e-4
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["placerec_digest"] == m.digest
    # dynamic batch: 1 and 5 images
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n in (1, 5):
        out = sess.run(None, {"images": np.zeros((n, 3, 64, 64), np.float32)})[0]
        assert out.shape == (n, m.embedder.dim)


def test_cli_export_of_a_checkpoint(tmp_path):
    m = load_model("resnet18", input_size=48, proj_dim=16)
    ck = save_checkpoint(tmp_path / "e.pt", m.embedder)
    r = CliRunner().invoke(app, ["export", str(ck), "--onnx", str(tmp_path / "e.onnx")])
    assert r.exit_code == 0, r.output
    assert "output embeddings [N, 16]" in r.output and "max abs difference" in r.output
    diff = float(r.output.rsplit(" ", 1)[1])
    assert diff < 1e-4


def test_onnx_backend_matches_torch_backend(tiny_wh, tmp_path):
    m = load_model("resnet18", input_size=64)
    man = read_manifest(tiny_wh / "manifest.csv").subset(range(8))
    geo = resolve_geometry(man)
    a, _ = embed_manifest(m, man, geo, EmbedOptions(workers=0, backend="torch"))
    b, _ = embed_manifest(m, man, geo, EmbedOptions(workers=0, backend="onnx", cache_dir=tmp_path))
    assert np.abs(a - b).max() < 1e-4
    x = torch.zeros(1, 3, 64, 64)
    assert run_model(m, x, EmbedOptions(backend="onnx", cache_dir=tmp_path)).shape == (1, m.embedder.dim)
