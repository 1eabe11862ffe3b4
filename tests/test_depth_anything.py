"""The depth-anything backend on a tiny randomly initialised Depth Anything saved to disk (no download)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")


def _tiny_depth_anything(folder, kind="metric"):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config
    from transformers.models.dpt.image_processing_pil_dpt import DPTImageProcessorPil

    backbone = Dinov2Config(hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32,
                            patch_size=14, image_size=56, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=16, neck_hidden_sizes=[8, 8, 8, 8],
                              fusion_hidden_size=8, head_hidden_size=8, depth_estimation_type=kind, max_depth=2)
    torch.manual_seed(0)
    DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(folder)
    DPTImageProcessorPil(size={"height": 56, "width": 56}, keep_aspect_ratio=False).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("models")
    _tiny_depth_anything(root / "da-metric")
    _tiny_depth_anything(root / "da-relative", kind="relative")
    return root


def test_predicts_metric_depth_at_frame_size(models):
    from dppipe.vision.depth import DepthAnythingMetric

    da = DepthAnythingMetric(models / "da-metric", device="cpu")
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    d = da.predict(rgb)
    assert d.shape == (48, 64) and d.dtype == np.float32 and np.isfinite(d).all()
    assert (d >= 0).all() and (d <= 2.0 + 1e-5).all()  # sigmoid head scaled by max_depth
    assert np.array_equal(d, da.predict(rgb))


def test_relative_weights_are_refused(models):
    from dppipe.errors import StageError
    from dppipe.vision.depth import DepthAnythingMetric

    with pytest.raises(StageError, match="predict 'relative' depth; a metric checkpoint is needed"):
        DepthAnythingMetric(models / "da-relative", device="cpu")


def test_stage_lifts_with_depth_anything(models, tmp_path, monkeypatch):
    from dppipe.run import run_stage
    from dppipe.store import Store
    from dppipe.testing import ingest_folder, make_episode
    from dppipe.vision.backends import weights_digest

    monkeypatch.setenv("DPPIPE_MODELS", str(models))
    monkeypatch.setenv("DPPIPE_DEVICE", "cpu")
    store = Store(tmp_path / "store")
    make_episode(tmp_path / "eps", n_frames=3, size=(96, 64))
    src = ingest_folder(store, tmp_path / "eps")["ep0"]
    seg = run_stage(store, "segment", {}, inputs={"source": src}, episode="ep0")
    params = {"backend": "depth-anything", "weights": "da-metric", "z_min_m": 0.01, "z_max_m": 5.0, "min_points": 8}
    key = run_stage(store, "depth_lift", params, inputs={"source": src, "masks": seg}, episode="ep0")
    art = store.open("depth_lift", key)
    assert art.manifest.spec.backend.digest == weights_digest(models / "da-metric")
    pts, ok = art.array("points"), art.array("valid")
    assert pts.shape == (3, 1, 128, 3)
    assert np.isfinite(pts[ok]).all() and np.isnan(pts[~ok]).all()
