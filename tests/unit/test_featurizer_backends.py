"""The featurizer's inference backends give torch's features, and their exported model is cached.

Tolerance (fp32 everywhere): every feature within MAX_ABS_DIFF of torch's and every crop's feature
vector at cosine >= MIN_COSINE with torch's. Measured on these crops: max abs diff 1.4e-5
(onnxruntime) and 1.7e-5 (openvino), cosine >= 0.9999997; the features themselves lie in 0..6.
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.featurizer import backends
from services.featurizer.extractors import EfficientNetLite0Extractor
from services.featurizer.featurize import FeaturizerParams, extractor_from_params

MAX_ABS_DIFF = 1e-4
MIN_COSINE = 0.99999
BATCH = 16      # 40 crops: two full batches (openvino's fixed-shape model) and a remainder of 8 (its dynamic one)
OTHER_BACKENDS = [pytest.param(b, marks=pytest.mark.skipif(not backends.installed(b), reason=f"{b} not installed"))
                  for b in (backends.ONNXRUNTIME, backends.OPENVINO)]


@pytest.fixture(scope="module")
def crops(core50_sample) -> list[np.ndarray]:
    """40 real CORe50 object crops (128 px), every third of them cut to a smaller off-centre square."""
    paths = sorted(Path(core50_sample).rglob("*.png"))[:40]
    assert len(paths) == 40, f"expected 40 CORe50 frames under {core50_sample}, found {len(paths)}"
    out = []
    for i, path in enumerate(paths):
        image = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        out.append(np.ascontiguousarray(image[10:90, 20:100] if i % 3 == 0 else image))
    return out


@pytest.fixture(scope="module")
def torch_features(crops) -> np.ndarray:
    return EfficientNetLite0Extractor(batch_size=BATCH, num_threads=1).extract(crops)


@pytest.fixture(scope="module")
def model_cache(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("models"))


def agreement(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(max abs difference, min cosine over rows)."""
    cosine = (a * b).sum(axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return float(np.abs(a - b).max()), float(cosine.min())


def test_preprocessing_without_torch_is_torchs_exactly(crops):
    extractor = EfficientNetLite0Extractor(batch_size=BATCH)
    expected = extractor._to_tensor(crops[:BATCH]).contiguous().numpy()
    got = extractor._to_array(crops[:BATCH])
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("backend", OTHER_BACKENDS)
def test_backend_features_agree_with_torch(backend, crops, torch_features, model_cache):
    extractor = EfficientNetLite0Extractor(batch_size=BATCH, num_threads=1, backend=backend,
                                           model_cache_dir=model_cache)
    assert extractor.backend == backend and extractor.config == {"mid_level_stage": 4, "backend": backend}
    features = extractor.extract(crops)
    assert features.shape == (40, 1280 + 112) and features.dtype == np.float32
    max_diff, min_cosine = agreement(features, torch_features)
    assert max_diff <= MAX_ABS_DIFF and min_cosine >= MIN_COSINE, (max_diff, min_cosine)
    # one crop alone (a batch of one, as the live featurizer sees) gives the same vector as in its batch
    max_diff, _ = agreement(extractor.extract(crops[5:6]), features[5:6])
    assert max_diff <= MAX_ABS_DIFF
    # the exported classifier head too: the same top-1 class for every crop
    ours = [top[0][0] for top in extractor.classify(crops, top_k=1)]
    reference = [top[0][0] for top in EfficientNetLite0Extractor(batch_size=BATCH).classify(crops, top_k=1)]
    assert ours == reference


def test_export_is_cached_reused_and_rebuilt_when_corrupt(crops, torch_features, tmp_path, monkeypatch):
    backend = next((b for b in (backends.ONNXRUNTIME, backends.OPENVINO) if backends.installed(b)), None)
    if backend is None:
        pytest.skip("neither onnxruntime nor openvino is installed")
    cache = str(tmp_path / "models")
    first = EfficientNetLite0Extractor(batch_size=BATCH, num_threads=1, backend=backend, model_cache_dir=cache)
    assert first.exported
    path = first.model_path
    assert os.path.dirname(path) == cache and "160px" in os.path.basename(path)
    assert sorted(os.listdir(cache)) == sorted([os.path.basename(path), os.path.basename(path) + ".json"])
    before = os.stat(path)

    calls = []
    real_export = backends.export_onnx
    monkeypatch.setattr(backends, "export_onnx", lambda *a, **k: (calls.append(a), real_export(*a, **k)))
    second = EfficientNetLite0Extractor(batch_size=BATCH, num_threads=1, backend=backend, model_cache_dir=cache)
    assert not second.exported and calls == []
    after = os.stat(path)
    assert (after.st_ino, after.st_mtime_ns, after.st_size) == (before.st_ino, before.st_mtime_ns, before.st_size)

    # corrupt it in place, same size: the checksum catches it and the model is exported again
    with open(path, "r+b") as f:
        f.seek(before.st_size // 2)
        f.write(b"\0" * 4096)
    third = EfficientNetLite0Extractor(batch_size=BATCH, num_threads=1, backend=backend, model_cache_dir=cache)
    assert third.exported and len(calls) == 1
    assert not [name for name in os.listdir(cache) if name.endswith(".tmp")]     # no temporary file left
    max_diff, min_cosine = agreement(third.extract(crops), torch_features)
    assert max_diff <= MAX_ABS_DIFF and min_cosine >= MIN_COSINE

    # a different input size is a different file
    other, exported = backends.ensure_onnx(128, cache_dir=cache)
    assert exported and other != path


def native_bf16() -> bool:
    return backends.installed(backends.OPENVINO) and backends.native_bf16()


@pytest.mark.skipif(not native_bf16(), reason="bf16 needs openvino and a CPU that computes bf16 natively")
def test_bf16_runs_in_bf16_and_stays_near_fp32(crops, torch_features, model_cache):
    extractor = EfficientNetLite0Extractor(batch_size=BATCH, num_threads=1, backend="openvino",
                                           model_cache_dir=model_cache, precision="bf16")
    assert extractor.precision == "bf16"
    # a feature cache of its own, apart from plain bf16's (before the split)
    assert extractor.config == {"mid_level_stage": 4, "backend": "openvino", "precision": "bf16",
                                "bf16_split": backends.BF16_SPLIT_VERSION}
    assert extractor.model_path.endswith(f"-bf16split{backends.BF16_SPLIT_VERSION}.onnx")
    max_diff, min_cosine = agreement(extractor.extract(crops), torch_features)
    # bf16 keeps 8 bits of mantissa: far from fp32's 1e-4 (so it did run in bf16), yet every crop's vector
    # points the same way. Measured on these crops: with the first block split, max abs diff 0.36 and cosine
    # >= 0.9981; plain bf16 (the model not split) gave 0.73 and 0.9907, which this bound refuses.
    assert max_diff > 1e-2 and min_cosine >= 0.997, (max_diff, min_cosine)


def test_round_to_bf16_ties_to_even():
    # bf16 keeps 7 mantissa bits: the numbers next to 1 are 1 + 2^-7 and 1 + 2^-6
    x = np.array([1.0, 1 + 2**-8, 1 + 3 * 2**-8, 1 + 2**-8 + 2**-20, -(1 + 3 * 2**-8), 0.0], np.float32)
    expected = np.array([1.0, 1.0, 1 + 2**-6, 1 + 2**-7, -(1 + 2**-6), 0.0], np.float32)
    np.testing.assert_array_equal(backends.round_to_bf16(x), expected)


def tiny_conv_model(weights: np.ndarray, bias: np.ndarray):
    """ONNX: x (1, 1, 3, 3) -> "first" Conv 3x3 (the given weights and bias) -> "second" Conv 1x1 (weight 2)."""
    from onnx import TensorProto, helper, numpy_helper
    nodes = [helper.make_node("Conv", ["x", "w1", "b1"], ["h"], name="/first/Conv"),
             helper.make_node("Conv", ["h", "w2"], ["y"], name="/second/Conv")]
    inits = [numpy_helper.from_array(weights, "w1"), numpy_helper.from_array(bias, "b1"),
             numpy_helper.from_array(np.full((1, 1, 1, 1), 2.0, np.float32), "w2")]
    graph = helper.make_graph(nodes, "tiny", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 3, 3])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)], inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", backends.OPSET)])


@pytest.mark.skipif(not backends.installed(backends.ONNXRUNTIME), reason="onnxruntime not installed")
def test_split_convolutions_keeps_the_function_with_bf16_exact_high_weights():
    import onnxruntime
    from onnx import numpy_helper
    # a cancelling edge filter, as in the first block: its weights are not bf16 numbers
    weights = np.array([[[[10.03, -10.01, 0.3], [1e-3, 0.0, -7.77], [5.5, -5.5, 1 + 2**-9]]]], np.float32)
    bias = np.array([0.25], np.float32)
    model = tiny_conv_model(weights, bias)
    x = np.arange(9, dtype=np.float32).reshape(1, 1, 3, 3) / 8
    # by hand: y = 2 (sum(w * x) + 0.25)
    expected = 2 * (float((weights.astype(np.float64) * x).sum()) + 0.25)

    def run(m) -> float:
        return float(onnxruntime.InferenceSession(m.SerializeToString()).run(["y"], {"x": x})[0].item())
    assert run(model) == pytest.approx(expected, abs=1e-5)

    assert backends.split_convolutions(model, "/first/") == 1
    assert [n.op_type for n in model.graph.node] == ["Conv", "Conv", "Add", "Conv"]     # "/second/" kept whole
    inits = {w.name: numpy_helper.to_array(w) for w in model.graph.initializer}
    assert "w1" not in inits                                    # the unsplit weights are not kept
    high, low = inits["w1.bf16_high"], inits["w1.bf16_low"]
    assert not (high.view(np.uint32) & 0xFFFF).any()            # exactly bf16 numbers
    np.testing.assert_array_equal(high + low, weights)          # nothing lost
    assert np.abs(low).max() <= np.abs(weights).max() * 2**-8 and np.abs(low).max() > 0
    assert run(model) == pytest.approx(expected, abs=1e-5)      # the same function
    assert backends.split_convolutions(model, "/absent/") == 0


@pytest.mark.skipif(not backends.installed(backends.OPENVINO), reason="openvino not installed")
def test_the_bf16_model_is_derived_once_and_again_when_its_source_changes(tmp_path):
    path, written = backends.ensure_bf16_onnx(128, cache_dir=str(tmp_path))
    assert written and os.path.exists(path + ".json")
    again, written = backends.ensure_bf16_onnx(128, cache_dir=str(tmp_path))
    assert again == path and not written
    # corrupting the derived file (same size) is caught by its checksum
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.seek(size // 2)
        f.write(b"\0" * 4096)
    assert backends.ensure_bf16_onnx(128, cache_dir=str(tmp_path)) == (path, True)
    # so is a new export of the source it was derived from
    source, _ = backends.ensure_onnx(128, cache_dir=str(tmp_path))
    os.unlink(source)
    assert backends.ensure_bf16_onnx(128, cache_dir=str(tmp_path)) == (path, True)


def test_bf16_is_refused_where_it_cannot_run(monkeypatch):
    with pytest.raises(ValueError, match="needs the openvino backend"):
        EfficientNetLite0Extractor(backend="torch", precision="bf16")
    with pytest.raises(ValueError, match="unknown precision"):
        backends.check_precision("fp16", "openvino")
    monkeypatch.setattr(backends, "native_bf16", lambda: False)
    with pytest.raises(ValueError, match="natively"):
        backends.check_precision("bf16", "openvino")
    assert backends.check_precision("fp32", "torch") == "fp32"
    assert FeaturizerParams().precision == "fp32"


def test_auto_precision_is_bf16_only_where_it_runs_natively(monkeypatch):
    monkeypatch.setattr(backends, "native_bf16", lambda: True)
    assert backends.resolve_precision("auto", "openvino") == "bf16"
    assert backends.resolve_precision("auto", "onnxruntime") == "fp32"
    assert backends.resolve_precision("auto", "torch") == "fp32"
    assert EfficientNetLite0Extractor(backend="torch", precision="auto").precision == "fp32"
    monkeypatch.setattr(backends, "native_bf16", lambda: False)
    assert backends.resolve_precision("auto", "openvino") == "fp32"
    assert backends.resolve_precision("fp32", "openvino") == "fp32"
    with pytest.raises(ValueError, match="natively"):
        backends.resolve_precision("bf16", "openvino")
    with pytest.raises(ValueError, match="unknown precision"):
        backends.resolve_precision("fp16", "openvino")


def test_the_featurizer_service_reports_what_auto_chose(monkeypatch):
    from types import SimpleNamespace
    from services.featurizer.service import FeaturizerWiring, build_parser
    monkeypatch.setattr(backends, "native_bf16", lambda: False)
    service = SimpleNamespace(info={}, keys=SimpleNamespace(segments=lambda: "rws/segments/**"),
                              subscribe=lambda *args, **kwargs: None)
    FeaturizerWiring(service, build_parser().parse_args(["--backend", "torch", "--precision", "auto"]))
    assert service.info == {"extractor": "efficientnet-lite0", "backend": "torch", "precision": "fp32"}


def test_auto_is_the_fastest_installed_and_unknown_names_fail():
    expected = next(b for b in backends.SPEED_ORDER if backends.installed(b))
    assert backends.resolve_backend("auto") == expected
    assert backends.resolve_backend("torch") == "torch"
    with pytest.raises(ValueError, match="unknown backend"):
        backends.resolve_backend("tensorrt")
    # torch features key on the mid-level columns' stage alone (a changed stage must not reuse a cache)
    assert EfficientNetLite0Extractor().config == {"mid_level_stage": 4}


def test_backend_parameter_builds_the_extractor(model_cache):
    assert FeaturizerParams().backend == "auto"
    assert extractor_from_params(FeaturizerParams(backend="torch")).backend == "torch"
    hog = extractor_from_params(FeaturizerParams(extractor="hog-color", backend="onnxruntime"))
    assert hog.name == "hog-color"      # a weight-free extractor ignores the backend
