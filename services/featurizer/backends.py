"""Inference backends of the Lite0 network: eager torch, ONNX Runtime, OpenVINO (fp32 on the CPU; OpenVINO
also bf16, where the CPU computes it natively).

The ONNX model is exported from our own torch model (:func:`backbone.build_lite0`,
the packaged weights) with ``torch.onnx.export`` at first use and cached on
disk, so nothing is downloaded. Its file name carries what determines it: the
model, the weight file's SHA-256, the input size and :data:`EXPORT_VERSION`;
a JSON sidecar holds the model file's own SHA-256, checked at every load, so
a truncated or corrupt file is exported again instead of used. Files are
written to a temporary name in the same folder and moved into place
(``os.replace``), so a reader never sees half a file and two processes
exporting at once both end with a whole one.

Preprocessing is the torch path's (the crops resized the same way, then
(x - 127) / 128 in float32); the backends differ only in the network's
arithmetic: features agree with torch to about 2e-5 (tests/unit/test_featurizer_backends.py).

Measured (benches/bench_featurizer.py, one thread, 160 px, batch 32, 256
crops): OpenVINO > ONNX Runtime > torch, so ``auto`` picks the first installed
of that order (:data:`SPEED_ORDER`).
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import secrets
import warnings

import numpy as np

from common import threads

log = logging.getLogger(__name__)

AUTO = "auto"
TORCH, ONNXRUNTIME, OPENVINO = "torch", "onnxruntime", "openvino"
BACKENDS = (TORCH, ONNXRUNTIME, OPENVINO)
SPEED_ORDER = (OPENVINO, ONNXRUNTIME, TORCH)     # fastest first, as measured
# Bump when the exported graph changes (outputs, opset, export options): older files are then not reused.
EXPORT_VERSION = 1
OPSET = 17
MODEL_NAME = "efficientnet-lite0"


FP32, BF16 = "fp32", "bf16"
PRECISIONS = (FP32, BF16)
_OPENVINO_PRECISION = {FP32: "f32", BF16: "bf16"}


def backend_choices() -> list[str]:
    """The values of --backend: auto, then every backend."""
    return [AUTO, *BACKENDS]


def installed(backend: str) -> bool:
    """Whether ``backend``'s package is installed (found, not imported)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {backend_choices()}")
    return importlib.util.find_spec(backend) is not None


def resolve_backend(backend: str) -> str:
    """``backend`` itself, or for ``auto`` the fastest installed one. Raises ValueError if it is not installed."""
    if backend == AUTO:
        return next(b for b in SPEED_ORDER if installed(b))
    if not installed(backend):
        extra = " (pip install openvino)" if backend == OPENVINO else ""
        raise ValueError(f"backend {backend!r} is not installed{extra}")
    return backend


def default_model_cache_dir() -> str:
    """$XDG_CACHE_HOME/rws/models (~/.cache/rws/models): beside rws eval's default feature cache."""
    return os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "rws", "models")


def file_sha256(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def onnx_model_path(cache_dir: str, weights_sha: str, input_size: int) -> str:
    """Where the export of these weights at this input size is cached."""
    return os.path.join(cache_dir, f"{MODEL_NAME}-w{weights_sha[:16]}-{int(input_size)}px-v{EXPORT_VERSION}.onnx")


def _valid(path: str) -> bool:
    try:
        with open(path + ".json") as f:
            meta = json.load(f)
        return meta.get("sha256") == file_sha256(path) and meta.get("export_version") == EXPORT_VERSION
    except (OSError, ValueError, AttributeError):
        return False


def _atomic_write(path: str, write) -> None:
    """``write(tmp)`` to a name of this process's own in the same folder, then move it to ``path``."""
    tmp = f"{path}.{os.getpid()}-{secrets.token_hex(4)}.tmp"
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def export_onnx(model, input_size: int, path: str) -> None:
    """Write ``model`` (timm Lite0) as ONNX: input "x" (n, 3, s, s) float32; outputs "features" (n, 1280), "logits"."""
    import torch

    class FeaturesAndLogits(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            pooled = self.net.forward_head(self.net.forward_features(x), pre_logits=True)
            return pooled, self.net.classifier(pooled)

    example = torch.zeros(2, 3, int(input_size), int(input_size))
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")     # the TorchScript exporter's deprecation notice
        torch.onnx.export(FeaturesAndLogits(model.eval()), (example,), path, dynamo=False,
                          input_names=["x"], output_names=["features", "logits"], opset_version=OPSET,
                          dynamic_axes={"x": {0: "n"}, "features": {0: "n"}, "logits": {0: "n"}},
                          do_constant_folding=True)


def ensure_onnx(input_size: int, weights_path: str | None = None, cache_dir: str | None = None,
                model=None) -> tuple[str, bool]:
    """The cached ONNX export for these weights and input size, exported first if missing or corrupt.

    ``model`` is the torch model to export (built from ``weights_path`` if
    None). Returns (path, whether it was exported now).
    """
    from services.featurizer import backbone
    weights = weights_path if weights_path is not None else backbone.default_weights_path()
    weights_sha = file_sha256(weights)
    cache_dir = cache_dir or default_model_cache_dir()
    path = onnx_model_path(cache_dir, weights_sha, input_size)
    if os.path.exists(path) and _valid(path):
        return path, False
    if os.path.exists(path):
        log.warning("the cached model %s does not match its checksum: exporting it again", path)
    os.makedirs(cache_dir, exist_ok=True)
    if model is None:
        model = backbone.build_lite0(weights)
    _atomic_write(path, lambda tmp: export_onnx(model, input_size, tmp))
    meta = {"model": MODEL_NAME, "weights_sha256": weights_sha, "input_size": int(input_size),
            "export_version": EXPORT_VERSION, "opset": OPSET, "sha256": file_sha256(path)}

    def write_meta(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1)
    _atomic_write(path + ".json", write_meta)
    log.info("exported %s", path)
    return path, True


class OnnxRuntimeRunner:
    """ONNX Runtime CPU session of the exported model (threads and spinning from common.threads)."""

    def __init__(self, path: str, num_threads: int | None):
        import onnxruntime
        self.session = onnxruntime.InferenceSession(path, threads.onnxruntime_session_options(num_threads),
                                                    providers=["CPUExecutionProvider"])

    def __call__(self, x: np.ndarray, head: bool) -> np.ndarray:
        return self.session.run(["logits" if head else "features"], {"x": x})[0]


def native_bf16() -> bool:
    """Whether OpenVINO's CPU device computes bf16 natively here (AVX-512 BF16 or AMX)."""
    import openvino
    return "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


def check_precision(precision: str, backend: str) -> str:
    """``precision`` if this backend and CPU can run it; raises ValueError naming what is missing.

    bf16 runs on OpenVINO only, and only where the CPU computes it natively:
    elsewhere OpenVINO would run fp32 under the bf16 name, or emulate it slowly.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {list(PRECISIONS)}")
    if precision == BF16:
        if backend != OPENVINO:
            raise ValueError(f"precision bf16 needs the openvino backend, not {backend!r}")
        if not native_bf16():
            raise ValueError("precision bf16 needs a CPU that computes bf16 natively (AVX-512 BF16 or AMX); "
                             "OpenVINO lists no BF16 among this CPU's capabilities")
    return precision


class OpenVinoRunner:
    """OpenVINO CPU model, fp32 or bf16: compiled for a batch of exactly ``batch_size`` and for any other size.

    The fixed-shape model is about 8% faster on full batches; the dynamic one
    takes the remainders (and the live featurizer's few masks a frame).
    """

    def __init__(self, path: str, num_threads: int | None, batch_size: int, input_size: int,
                 precision: str = FP32):
        import openvino
        core = openvino.Core()
        config = threads.openvino_config(num_threads, _OPENVINO_PRECISION[precision])
        self.batch_size = batch_size
        self.dynamic = core.compile_model(core.read_model(path), "CPU", config)
        fixed = core.read_model(path)
        fixed.reshape({"x": [batch_size, 3, input_size, input_size]})
        self.fixed = core.compile_model(fixed, "CPU", config)
        self._requests: dict[bool, object] = {}

    def __call__(self, x: np.ndarray, head: bool) -> np.ndarray:
        full = len(x) == self.batch_size
        if full not in self._requests:
            self._requests[full] = (self.fixed if full else self.dynamic).create_infer_request()
        request = self._requests[full]
        request.infer({"x": x})
        return np.array(request.get_tensor("logits" if head else "features").data, dtype=np.float32)
