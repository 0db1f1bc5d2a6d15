"""Inference backends of the Lite0 network: eager torch, ONNX Runtime, OpenVINO (fp32 on the CPU; OpenVINO
also bf16, where the CPU computes it natively, with the first block kept nearly exact).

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
EXPORT_VERSION = 2     # 2: "features" carries the mid-level columns after Phi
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


def _write_sidecar(path: str, meta: dict) -> None:
    """``path``.json: ``meta`` and the model file's SHA-256, which :func:`_valid` checks at every load."""
    meta = {**meta, "sha256": file_sha256(path)}

    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(meta, f, indent=1)
    _atomic_write(path + ".json", write)


def export_onnx(model, input_size: int, path: str) -> None:
    """Write ``model`` (timm Lite0) as ONNX: input "x" (n, 3, s, s) float32; outputs "features" (n, 1392: Phi,
    then the mid-level columns, as backbone.phi_and_mid_level) and "logits" (n, 1000)."""
    import torch
    from services.featurizer import backbone

    class FeaturesAndLogits(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, x):
            phi, mid = backbone.phi_and_mid_level(self.net, x)
            return torch.cat([phi, mid], dim=1), self.net.classifier(phi)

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
    _write_sidecar(path, {"model": MODEL_NAME, "weights_sha256": weights_sha, "input_size": int(input_size),
                          "export_version": EXPORT_VERSION, "opset": OPSET})
    log.info("exported %s", path)
    return path, True


# bf16 keeps 8 bits of mantissa. Some of the first block's depthwise filters (BN folded in) have weights of up
# to ±18 that sum to nearly 0 (edge filters), so their rounding does not cancel. Measured on 640 turntable
# crops (features' cosine to fp32, worst / median): all bf16 0.971 / 0.9958; that block alone in fp32 0.998 /
# 0.9994; any later part in fp32 instead, no better than all bf16. Its convolutions therefore run as two,
# summed: the weights rounded to bf16, and the remainder (itself rounded, so each weight is kept to about
# 2^-17 of itself): 0.9954 / 0.9994, in one compiled model, at plain bf16's speed within the noise.
BF16_SPLIT_PREFIX = "/blocks.0/"      # the first block's nodes, as the export (v2) names them
BF16_SPLIT_VERSION = 1


def round_to_bf16(a: np.ndarray) -> np.ndarray:
    """float32 ``a`` rounded to the nearest bfloat16 (ties to even), as float32."""
    bits = np.ascontiguousarray(a, dtype=np.float32).view(np.uint32).astype(np.uint64)
    bits = (bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000
    return bits.astype(np.uint32).view(np.float32).reshape(np.shape(a))


def split_convolutions(model, name_prefix: str) -> int:
    """Replace every Conv node of ONNX ``model`` whose name starts with ``name_prefix`` by two convolutions
    of the same input, summed: one with the weights rounded to bf16 (and the bias), one with the remainder.
    Returns how many were split; the model computes the same function."""
    from onnx import helper, numpy_helper
    weights = {w.name: w for w in model.graph.initializer}
    nodes, split = [], 0
    for node in model.graph.node:
        if node.op_type != "Conv" or not node.name.startswith(name_prefix) or node.input[1] not in weights:
            nodes.append(node)
            continue
        w = numpy_helper.to_array(weights[node.input[1]])
        high, low = round_to_bf16(w), w - round_to_bf16(w)
        out = node.output[0]
        names = {part: f"{node.input[1]}.bf16_{part}" for part in ("high", "low")}
        model.graph.initializer.extend([numpy_helper.from_array(high, names["high"]),
                                        numpy_helper.from_array(low.astype(np.float32), names["low"])])
        for part, inputs in (("high", [node.input[0], names["high"], *node.input[2:]]),
                             ("low", [node.input[0], names["low"]])):
            conv = helper.make_node("Conv", inputs, [f"{out}.{part}"], name=f"{node.name}.{part}")
            conv.attribute.extend(node.attribute)
            nodes.append(conv)
        nodes.append(helper.make_node("Add", [f"{out}.high", f"{out}.low"], [out], name=f"{node.name}.sum"))
        split += 1
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {name for node in nodes for name in node.input}
    kept = [w for w in model.graph.initializer if w.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(kept)
    return split


def ensure_bf16_onnx(input_size: int, weights_path: str | None = None, cache_dir: str | None = None,
                     model=None) -> tuple[str, bool]:
    """The cached model for bf16 (:func:`ensure_onnx`'s, with the first block's convolutions split by
    :func:`split_convolutions`), derived first if missing, corrupt or from another export. Returns
    (path, whether it was written now)."""
    import onnx
    source, exported = ensure_onnx(input_size, weights_path, cache_dir, model)
    path = source[:-len(".onnx")] + f"-bf16split{BF16_SPLIT_VERSION}.onnx"
    source_sha = file_sha256(source)
    if not exported and os.path.exists(path) and _valid(path):
        with open(path + ".json") as f:
            if json.load(f).get("source_sha256") == source_sha:
                return path, False
    graph = onnx.load(source)
    if split_convolutions(graph, BF16_SPLIT_PREFIX) == 0:
        raise RuntimeError(f"no convolution named {BF16_SPLIT_PREFIX}* in {source}: the export's node names "
                           "changed, so the bf16 model cannot keep its first block exact")
    _atomic_write(path, lambda tmp: onnx.save(graph, tmp))
    _write_sidecar(path, {"model": MODEL_NAME, "input_size": int(input_size), "export_version": EXPORT_VERSION,
                          "bf16_split_version": BF16_SPLIT_VERSION, "source_sha256": source_sha})
    log.info("wrote %s", path)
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


def precision_choices() -> list[str]:
    """The values of --precision: auto, then every precision."""
    return [AUTO, *PRECISIONS]


def resolve_precision(precision: str, backend: str) -> str:
    """The precision ``precision`` names on the resolved ``backend``.

    auto is bf16 where the backend is openvino and the CPU computes bf16
    natively, fp32 elsewhere; fp32 and bf16 are checked by :func:`check_precision`.
    """
    if precision == AUTO:
        return BF16 if backend == OPENVINO and native_bf16() else FP32
    return check_precision(precision, backend)


def check_precision(precision: str, backend: str) -> str:
    """``precision`` if this backend and CPU can run it; raises ValueError naming what is missing.

    bf16 runs on OpenVINO only, and only where the CPU computes it natively:
    elsewhere OpenVINO would run fp32 under the bf16 name, or emulate it slowly.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {precision_choices()}")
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
