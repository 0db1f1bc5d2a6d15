"""Data types shared by every stage: frames, ground truth, segments, sequences, triplets.

All images are numpy arrays in row-major (height, width[, channels]) order.
Colour is RGB uint8, depth is uint16 millimetres with 0 meaning "no reading".
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics, in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def as_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                   int(d["width"]), int(d["height"]))


@dataclass
class Frame:
    """One RGB-D camera frame of one video."""

    video_id: str
    index: int
    timestamp_ns: int
    color: np.ndarray                 # (H, W, 3) uint8 RGB
    depth_mm: np.ndarray | None       # (H, W) uint16 millimetres, 0 = no reading
    intrinsics: Intrinsics | None
    camera_id: str = "cam0"


@dataclass
class GroundTruth:
    """Evaluation-only annotation of a frame: which pixel shows which instance.

    ``instance_mask`` holds 0 for background and a global instance id (>= 1)
    elsewhere; ``instance_category`` maps each instance id to its category id.
    """

    video_id: str
    index: int
    instance_mask: np.ndarray         # (H, W) integer, 0 = background
    instance_category: dict[int, int]


@dataclass
class Segment:
    """One object mask in one frame, stored cropped to its bounding box.

    ``box`` is (x0, y0, x1, y1) in pixels with x1, y1 exclusive; ``mask`` is a
    boolean array of shape (y1 - y0, x1 - x0).
    """

    video_id: str
    frame_index: int
    box: tuple[int, int, int, int]
    mask: np.ndarray

    @property
    def area(self) -> int:
        return int(self.mask.sum())

    @classmethod
    def from_full_mask(cls, video_id: str, frame_index: int, full_mask: np.ndarray) -> "Segment | None":
        """Crop a full-frame boolean mask to its box; None if the mask is empty."""
        ys, xs = np.nonzero(full_mask)
        if len(ys) == 0:
            return None
        x0, x1, y0, y1 = int(xs.min()), int(xs.max()) + 1, int(ys.min()), int(ys.max()) + 1
        return cls(video_id, frame_index, (x0, y0, x1, y1), full_mask[y0:y1, x0:x1].copy())

    def full_mask(self, height: int, width: int) -> np.ndarray:
        out = np.zeros((height, width), dtype=bool)
        x0, y0, x1, y1 = self.box
        out[y0:y1, x0:x1] = self.mask
        return out


@dataclass
class Sequence:
    """A tracked object: the segments of one instance along one video."""

    sequence_id: str
    video_id: str
    segments: list[Segment] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.segments)


@dataclass
class ClosedSequence:
    """A sequence the tracker closed, with its camera and the features of its masks (in mask order)."""

    camera_id: str
    sequence: Sequence
    features: np.ndarray        # (len(sequence), d) float32, finite
    extractor: str


@dataclass
class Triplets:
    """Index triplets with a confidence each.

    ``anchor``, ``positive``, ``negative`` are int arrays of equal length
    (sequence indices or mask indices, as the producer documents);
    ``confidence`` is float in [0, 1].
    """

    anchor: np.ndarray
    positive: np.ndarray
    negative: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.anchor)
