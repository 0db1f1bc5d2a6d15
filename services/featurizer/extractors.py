"""Feature extractors: uint8 RGB crops in, one float32 vector per crop out.

Every extractor follows :class:`FeatureExtractor` so later stages (global
clustering, sequence graph, projection training) can swap the generic
features Phi(O) of the paper without caring where they come from.
:func:`make_extractor` builds one by name.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import TYPE_CHECKING

import cv2
import numpy as np

from common.descriptors import LAYOUTS
from services.featurizer.crops import BACKGROUND_GREY

# torch and the backbone (timm) are imported by the extractor that needs them, when it is built:
# importing this module (for the registry's names, or the HOG extractor) costs no torch import.
if TYPE_CHECKING:
    import torch


def _check_crops(crops: Sequence[np.ndarray]) -> None:
    for i, crop in enumerate(crops):
        if (not isinstance(crop, np.ndarray) or crop.dtype != np.uint8 or crop.ndim != 3
                or crop.shape[2] != 3 or crop.shape[0] < 1 or crop.shape[1] < 1):
            raise ValueError(f"crop {i} must be a non-empty (h, w, 3) uint8 RGB array, got "
                             f"{getattr(crop, 'shape', None)} {getattr(crop, 'dtype', None)}")


def _resize(image: np.ndarray, size: int, enlarge: int) -> np.ndarray:
    """Resize to (size, size): area averaging when shrinking, ``enlarge`` otherwise."""
    if image.shape[:2] == (size, size):
        return image
    shrinking = min(image.shape[:2]) >= size
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA if shrinking else enlarge)


class FeatureExtractor(ABC):
    """Maps a list of crops to a feature matrix.

    Subclasses set ``name`` (the key of :func:`make_extractor`) and ``dim``,
    and implement :meth:`extract`: crops are uint8 RGB (h, w, 3) arrays of any
    size; the result is a float32 array of shape (len(crops), dim).
    """

    name: str
    dim: int

    @abstractmethod
    def extract(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """Return the (n, dim) float32 features of ``n`` crops."""


class EfficientNetLite0Extractor(FeatureExtractor):
    """Pooled ImageNet features of EfficientNet-Lite0: Phi (1280) then a mid-level descriptor (112).

    Phi is the global average of the last feature map (after conv_head, its
    BN and ReLU6), i.e. what feeds the classifier. The last 112 columns are
    the global average of stage 4's output (backbone.phi_and_mid_level),
    read only by the final sequence partition; common.descriptors splits the
    two.

    Parameters
    ----------
    input_size : side in pixels every crop is resized to (non-square crops
        are stretched; :func:`crop_segment` makes square ones). Default 160:
        on 1-2 CPU threads it runs about 2.5x faster than 224 and, for object
        crops of 64-96 px (typical in 320x240 frames) upsampled to the input
        size, classified 24 crops of three hand-checked photos best of
        224/192/160/128 (mean probability of the right classes, 96 px crops:
        0.17/0.22/0.30/0.24; 64 px crops: 0.12/0.16/0.19/0.08). Speed: see
        benches/bench_featurizer.py.
    batch_size : crops per forward pass; bounds memory, not the result.
    num_threads : torch CPU threads used during :meth:`extract` and
        :meth:`classify` (restored afterwards); None leaves torch's setting.
    channels_last : run convolutions in NHWC memory layout, which oneDNN's
        depthwise kernels run markedly faster on CPU (1.3-2.3x measured).
    weights_path : state-dict file; None uses the packaged ImageNet weights.
    backend : "torch" (eager), "onnxruntime" or "openvino" (the same network
        and weights exported to ONNX, fp32; see services/featurizer/backends.py),
        or "auto": the fastest installed. The resolved name is ``self.backend``.
    model_cache_dir : where the ONNX export is cached (default
        ``~/.cache/rws/models``); unused by torch.
    precision : "fp32", or "bf16" on the openvino backend where the CPU
        computes bf16 natively (about twice as fast; the first block kept
        nearly exact, see backends.split_convolutions; features within cosine
        0.995 of fp32's, see FeaturizerParams.precision), or "auto": bf16
        where it runs natively, fp32 elsewhere. The resolved name is
        ``self.precision``.
    """

    name = "efficientnet-lite0"
    dim = 1280 + 112    # backbone.FEATURE_DIM + backbone.MID_LEVEL_DIM (checked when the model is built)

    def __init__(self, input_size: int = 160, batch_size: int = 64, num_threads: int | None = None,
                 channels_last: bool = True, weights_path: str | None = None, backend: str = "torch",
                 model_cache_dir: str | None = None, precision: str = "fp32"):
        from services.featurizer import backbone, backends
        assert LAYOUTS[self.name] == (backbone.FEATURE_DIM, backbone.MID_LEVEL_DIM)
        assert sum(LAYOUTS[self.name]) == self.dim
        self.backend = backends.resolve_backend(backend)
        self.precision = backends.resolve_precision(precision, self.backend)
        if int(input_size) != input_size or input_size < 32:
            raise ValueError(f"input_size must be an integer >= 32, got {input_size!r}")
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        if num_threads is not None and (int(num_threads) != num_threads or num_threads < 1):
            raise ValueError(f"num_threads must be a positive integer or None, got {num_threads!r}")
        self.input_size = int(input_size)
        self.batch_size = int(batch_size)
        self.num_threads = num_threads
        self.channels_last = bool(channels_last)
        self.exported = False       # whether this construction exported the ONNX model (not read from the cache)
        if self.backend != backends.TORCH:
            ensure = backends.ensure_bf16_onnx if self.precision == backends.BF16 else backends.ensure_onnx
            path, self.exported = ensure(self.input_size, weights_path, model_cache_dir)
            self.model_path = path
            self._runner = (backends.OnnxRuntimeRunner(path, num_threads) if self.backend == backends.ONNXRUNTIME
                            else backends.OpenVinoRunner(path, num_threads, self.batch_size, self.input_size,
                                                         self.precision))
            return
        import torch
        self.model = backbone.build_lite0(weights_path)
        if self.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)

    @property
    def config(self) -> dict:
        """What the feature cache keys on beyond the name: the mid-level columns' stage, the backend, where
        it is not torch (whose features were cached before backends existed), and the precision, where it
        is not fp32 (with the version of the bf16 model's split first block, which changed its features)."""
        from services.featurizer import backbone
        config = {"mid_level_stage": backbone.MID_LEVEL_STAGE}
        if self.backend != "torch":
            config["backend"] = self.backend
        if self.precision == "fp32":
            return config
        from services.featurizer import backends
        return {**config, "precision": self.precision, "bf16_split": backends.BF16_SPLIT_VERSION}

    def _to_array(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """The batch as (n, 3, s, s) float32, exactly as :meth:`_to_tensor` makes it, without torch."""
        from services.featurizer import backbone
        batch = np.stack([_resize(c, self.input_size, cv2.INTER_CUBIC) for c in crops])
        x = batch.transpose(0, 3, 1, 2).astype(np.float32, order="C")     # NCHW: transposed while still uint8
        x -= np.float32(backbone.INPUT_MEAN)
        x /= np.float32(backbone.INPUT_STD)
        return x

    def _to_tensor(self, crops: Sequence[np.ndarray]) -> torch.Tensor:
        import torch
        from services.featurizer import backbone
        # Bicubic enlarging, as timm's evaluation transform for this model.
        batch = np.stack([_resize(c, self.input_size, cv2.INTER_CUBIC) for c in crops])
        x = torch.from_numpy(batch).permute(0, 3, 1, 2).float()
        x = (x - backbone.INPUT_MEAN) / backbone.INPUT_STD
        memory_format = torch.channels_last if self.channels_last else torch.contiguous_format
        return x.contiguous(memory_format=memory_format)

    def _run(self, images: Sequence[np.ndarray], head: bool) -> np.ndarray:
        from services.featurizer import backbone
        _check_crops(images)
        width = backbone.NUM_CLASSES if head else self.dim
        if len(images) == 0:
            return np.zeros((0, width), dtype=np.float32)
        if self.backend != "torch":
            return np.concatenate([self._runner(self._to_array(images[start:start + self.batch_size]), head)
                                   for start in range(0, len(images), self.batch_size)]).astype(np.float32, copy=False)
        import torch
        previous_threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            outputs = []
            with torch.inference_mode():
                for start in range(0, len(images), self.batch_size):
                    x = self._to_tensor(images[start:start + self.batch_size])
                    phi, mid = backbone.phi_and_mid_level(self.model, x)
                    outputs.append(self.model.classifier(phi) if head else torch.cat([phi, mid], dim=1))
        finally:
            if self.num_threads is not None:
                torch.set_num_threads(previous_threads)
        return torch.cat(outputs).numpy().astype(np.float32, copy=False)

    def extract(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """Return the (n, 1392) float32 features (Phi, then the mid-level columns) of ``n`` uint8 RGB crops."""
        return self._run(crops, head=False)

    def classify(self, images: Sequence[np.ndarray], top_k: int = 5) -> list[list[tuple[int, float]]]:
        """ImageNet top-k of each uint8 RGB image as (class index, probability), best first.

        Class names: ``timm.data.ImageNetInfo().index_to_description(index)``.
        Meant for checking that the weights loaded correctly.
        """
        import torch
        from services.featurizer import backbone
        if int(top_k) != top_k or not 1 <= top_k <= backbone.NUM_CLASSES:
            raise ValueError(f"top_k must be an integer in 1..{backbone.NUM_CLASSES}, got {top_k!r}")
        probabilities = torch.from_numpy(self._run(images, head=True)).softmax(dim=1)
        values, indices = probabilities.topk(int(top_k), dim=1)
        return [[(int(i), float(p)) for i, p in zip(row_i, row_p)]
                for row_i, row_p in zip(indices.tolist(), values.tolist())]


def hog_descriptor(grey: np.ndarray, cell: int, bins: int = 9) -> np.ndarray:
    """Dalal-Triggs HOG of a grey image whose sides are multiples of ``cell``.

    Unsigned gradient orientations (0-180 degrees) from 3x3 Sobel filters
    vote, weighted by magnitude and split linearly between the two nearest
    of ``bins`` orientation bins, into non-overlapping cell x cell cells.
    Blocks of 2x2 cells, moved by one cell, are L2-Hys normalised (L2,
    clipped at 0.2, L2 again) and concatenated: the length is
    (rows - 1) * (cols - 1) * 4 * bins for rows x cols cells.
    OpenCV 5 builds ship no HOGDescriptor, so it is computed here from
    OpenCV's gradients, identically whatever the OpenCV version.
    """
    g = grey.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    magnitude, angle = cv2.cartToPolar(gx, gy, angleInDegrees=True)
    position = (angle % 180.0) / (180.0 / bins) - 0.5   # bin centres at 0.5, 1.5, ... bins
    low = np.floor(position)
    upper_share = position - low
    low_bin = low.astype(np.int64) % bins
    high_bin = (low_bin + 1) % bins
    rows, cols = g.shape[0] // cell, g.shape[1] // cell
    cell_index = (np.arange(rows * cell)[:, None] // cell) * cols + np.arange(cols * cell)[None, :] // cell
    votes = np.bincount((cell_index * bins + low_bin).ravel(), (magnitude * (1 - upper_share)).ravel(),
                        minlength=rows * cols * bins)
    votes += np.bincount((cell_index * bins + high_bin).ravel(), (magnitude * upper_share).ravel(),
                         minlength=rows * cols * bins)
    cells = votes.reshape(rows, cols, bins)
    blocks = np.concatenate([cells[:-1, :-1], cells[:-1, 1:], cells[1:, :-1], cells[1:, 1:]], axis=2)
    blocks = blocks.reshape(-1, 4 * bins)
    blocks /= np.linalg.norm(blocks, axis=1, keepdims=True) + 1e-6
    blocks = np.minimum(blocks, 0.2)
    blocks /= np.linalg.norm(blocks, axis=1, keepdims=True) + 1e-6
    return blocks.ravel().astype(np.float32)


class HogColorExtractor(FeatureExtractor):
    """Weight-free shape and colour features: HOG of the grey crop + HSV histogram.

    The crop is resized to ``hog_size`` squared, converted to grey and
    described by :func:`hog_descriptor` (``cell`` px cells, 9 orientation
    bins); the colour part is a joint H x S x V histogram of the crop
    (``hsv_bins`` bins per channel, cv2.calcHist). Each part is
    L2-normalised on its own so shape and colour weigh the same.

    Pixels exactly equal to ``ignore_rgb`` are left out of the colour
    histogram, because :func:`crop_segment` paints the background that grey
    and it should not count as the object's colour; pass None to count every
    pixel. A crop with no counted pixel has an all-zero colour part.

    Defaults: hog_size=64, cell=8, hsv_bins=(8, 4, 4) give
    dim = 7 * 7 blocks * 4 cells * 9 bins + 8 * 4 * 4 = 1764 + 128 = 1892.
    """

    name = "hog-color"

    def __init__(self, hog_size: int = 64, cell: int = 8, hsv_bins: tuple[int, int, int] = (8, 4, 4),
                 ignore_rgb: tuple[int, int, int] | None = (BACKGROUND_GREY,) * 3):
        if int(cell) != cell or cell < 2:
            raise ValueError(f"cell must be an integer >= 2, got {cell!r}")
        if int(hog_size) != hog_size or hog_size < 2 * cell or hog_size % cell:
            raise ValueError(f"hog_size must be a multiple of cell ({cell}) and at least 2 cells, "
                             f"got {hog_size!r}")
        if len(hsv_bins) != 3 or any(int(b) != b or b < 1 for b in hsv_bins):
            raise ValueError(f"hsv_bins must be three positive integers, got {hsv_bins!r}")
        self.hog_size = int(hog_size)
        self.cell = int(cell)
        self.hsv_bins = tuple(int(b) for b in hsv_bins)
        self.ignore_rgb = None if ignore_rgb is None else np.array(ignore_rgb, dtype=np.uint8)
        cells = self.hog_size // self.cell
        self.hog_dim = (cells - 1) ** 2 * 4 * 9
        self.dim = self.hog_dim + int(np.prod(self.hsv_bins))

    @staticmethod
    def _unit(v: np.ndarray) -> np.ndarray:
        norm = float(np.linalg.norm(v))
        return v / norm if norm > 0 else v

    def _one(self, crop: np.ndarray) -> np.ndarray:
        small = _resize(crop, self.hog_size, cv2.INTER_LINEAR)
        hog = hog_descriptor(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), self.cell)
        hsv = cv2.cvtColor(crop, cv2.COLOR_RGB2HSV)
        mask = None
        if self.ignore_rgb is not None:
            mask = np.any(crop != self.ignore_rgb, axis=2).astype(np.uint8)
        # OpenCV's 8-bit hue spans 0..179; saturation and value 0..255.
        hist = cv2.calcHist([hsv], [0, 1, 2], mask, list(self.hsv_bins), [0, 180, 0, 256, 0, 256]).ravel()
        return np.concatenate([self._unit(hog), self._unit(hist)]).astype(np.float32)

    def extract(self, crops: Sequence[np.ndarray]) -> np.ndarray:
        """Return the (n, dim) float32 HOG + colour features of ``n`` uint8 RGB crops."""
        _check_crops(crops)
        if len(crops) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        return np.stack([self._one(np.ascontiguousarray(c)) for c in crops])


EXTRACTORS: dict[str, type[FeatureExtractor]] = {
    EfficientNetLite0Extractor.name: EfficientNetLite0Extractor,
    HogColorExtractor.name: HogColorExtractor,
}
_EXTRACTORS = EXTRACTORS    # the former private name


def extractor_names() -> list[str]:
    """The names :func:`make_extractor` knows, in registry order (the choices of every --extractor flag)."""
    return list(EXTRACTORS)


def make_extractor(name: str, **kwargs) -> FeatureExtractor:
    """Build the extractor called ``name`` ("efficientnet-lite0" or "hog-color").

    ``kwargs`` go to its constructor. Raises ValueError for an unknown name.
    """
    if name not in EXTRACTORS:
        raise ValueError(f"unknown extractor {name!r}; choose one of {sorted(EXTRACTORS)}")
    return EXTRACTORS[name](**kwargs)
