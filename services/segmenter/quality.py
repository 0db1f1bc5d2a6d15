"""Segmentation quality against ground-truth instance masks.

Ground-truth masks hold 0 for background and an instance id >= 1 elsewhere
(:class:`common.types.GroundTruth.instance_mask`).  Predicted segments are
:class:`common.types.Segment` objects, which may overlap each other.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from common.types import Segment


def _instance_overlap(segment: Segment, gt_mask: np.ndarray) -> np.ndarray:
    """Pixels of ``segment`` on each ground-truth id: (max id + 1,) int64, index 0 = background."""
    x0, y0, x1, y1 = segment.box
    inside = gt_mask[y0:y1, x0:x1][segment.mask]
    return np.bincount(inside.astype(np.int64), minlength=int(gt_mask.max()) + 1)


def assign_instances(segment: Segment, gt_mask: np.ndarray, min_fraction: float = 0.5) -> int:
    """Ground-truth instance id covering at least ``min_fraction`` of the segment's pixels, else 0.

    segment: a Segment in the frame of ``gt_mask`` ((H, W) int, 0 = background).
    Returns the id (>= 1) with the most pixels under the segment if that share
    is >= min_fraction of the segment's area, 0 otherwise (mostly background,
    or no single instance dominates, or an empty segment).
    """
    overlap = _instance_overlap(segment, gt_mask)
    if segment.area == 0 or len(overlap) < 2:
        return 0
    best = int(np.argmax(overlap[1:])) + 1
    return best if overlap[best] >= min_fraction * segment.area else 0


def _frame_overlaps(segments: list[Segment], gt_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(intersection (n_gt, n_pred), gt areas (n_gt,), pred areas (n_pred,)) for the ids present in gt_mask."""
    ids = np.unique(gt_mask)
    ids = ids[ids > 0]
    gt_area = np.bincount(gt_mask.ravel().astype(np.int64), minlength=int(gt_mask.max()) + 1)[ids]
    inter = np.zeros((len(ids), len(segments)), dtype=np.int64)
    for k, segment in enumerate(segments):
        inter[:, k] = _instance_overlap(segment, gt_mask)[ids]
    pred_area = np.array([s.area for s in segments], dtype=np.int64)
    return inter, gt_area, pred_area


def _matched_pairs(inter: np.ndarray, gt_area: np.ndarray, pred_area: np.ndarray,
                   iou_match: float) -> list[tuple[int, int, float]]:
    """(gt row, pred column, IoU) of the one-to-one pairs (Hungarian, maximising total IoU) with IoU >= iou_match."""
    if inter.size == 0:
        return []
    iou = inter / (gt_area[:, None] + pred_area[None, :] - inter)
    rows, cols = linear_sum_assignment(iou, maximize=True)
    return [(int(r), int(c), float(iou[r, c])) for r, c in zip(rows, cols) if iou[r, c] >= iou_match]


def _rate(count: int, total: int) -> float:
    return count / total if total else float("nan")


def segmentation_quality(segments_per_frame: list[list[Segment]], gt_masks: list[np.ndarray],
                         iou_match: float = 0.5, cover_fraction: float = 0.2) -> dict:
    """Score predicted segments against ground-truth instance masks, pooled over frames.

    segments_per_frame[t] are the predictions for the frame whose ground truth
    is gt_masks[t] ((H, W) int, 0 = background, instance ids >= 1).  In each
    frame, ground-truth instances and predicted segments are paired one to
    one maximising the total IoU (Hungarian assignment); a pair is *matched*
    when its IoU >= ``iou_match``.

    Returns a dict:

    - ``n_frames``, ``n_gt`` (instances present, summed over frames),
      ``n_pred`` (predicted segments), ``n_matched`` (matched pairs);
    - ``mean_iou``: mean IoU of the matched pairs;
    - ``recall`` = n_matched / n_gt, ``precision`` = n_matched / n_pred;
    - ``n_over_segmented`` / ``over_segmentation_rate``: ground-truth
      instances of which two or more predicted segments each cover at least
      ``cover_fraction`` of the instance's pixels, as a count and as a
      fraction of n_gt;
    - ``n_under_segmented`` / ``under_segmentation_rate``: predicted segments
      that cover at least ``cover_fraction`` of the pixels of each of two or
      more ground-truth instances, as a count and as a fraction of n_pred;
    - ``n_background``: predicted segments with at least half their pixels
      on background (a table, a wall or clutter taken for an object).

    Rates and the mean IoU are NaN when their denominator is 0.
    """
    if len(segments_per_frame) != len(gt_masks):
        raise ValueError(f"{len(segments_per_frame)} frames of segments but {len(gt_masks)} ground-truth masks")
    n_gt = n_pred = n_over = n_under = n_background = 0
    matched_iou: list[float] = []
    for segments, gt_mask in zip(segments_per_frame, gt_masks):
        inter, gt_area, pred_area = _frame_overlaps(segments, gt_mask)
        n_gt += len(gt_area)
        n_pred += len(pred_area)
        n_background += int(np.count_nonzero(inter.sum(axis=0) * 2 <= pred_area))
        if inter.size == 0:
            continue
        matched_iou += [v for _, _, v in _matched_pairs(inter, gt_area, pred_area, iou_match)]
        covers = inter >= cover_fraction * gt_area[:, None]  # (gt, pred): pred covers a substantial part of gt
        n_over += int(np.count_nonzero(covers.sum(axis=1) >= 2))
        n_under += int(np.count_nonzero(covers.sum(axis=0) >= 2))
    n_matched = len(matched_iou)
    return {
        "n_frames": len(gt_masks),
        "n_gt": n_gt,
        "n_pred": n_pred,
        "n_matched": n_matched,
        "mean_iou": float(np.mean(matched_iou)) if matched_iou else float("nan"),
        "recall": _rate(n_matched, n_gt),
        "precision": _rate(n_matched, n_pred),
        "n_over_segmented": n_over,
        "over_segmentation_rate": _rate(n_over, n_gt),
        "n_under_segmented": n_under,
        "under_segmentation_rate": _rate(n_under, n_pred),
        "n_background": n_background,
    }


def combine_quality(parts: list[dict]) -> dict | None:
    """Pool several :func:`segmentation_quality` results (e.g. of successive chunks of
    frames) into the result over all their frames; None for no parts."""
    if not parts:
        return None
    counts = {k: sum(p[k] for p in parts) for k in
              ("n_frames", "n_gt", "n_pred", "n_matched", "n_over_segmented", "n_under_segmented", "n_background")}
    iou_sum = sum(p["mean_iou"] * p["n_matched"] for p in parts if p["n_matched"])
    return {
        **{k: counts[k] for k in ("n_frames", "n_gt", "n_pred", "n_matched")},
        "mean_iou": iou_sum / counts["n_matched"] if counts["n_matched"] else float("nan"),
        "recall": _rate(counts["n_matched"], counts["n_gt"]),
        "precision": _rate(counts["n_matched"], counts["n_pred"]),
        "n_over_segmented": counts["n_over_segmented"],
        "over_segmentation_rate": _rate(counts["n_over_segmented"], counts["n_gt"]),
        "n_under_segmented": counts["n_under_segmented"],
        "under_segmentation_rate": _rate(counts["n_under_segmented"], counts["n_pred"]),
        "n_background": counts["n_background"],
    }


def quality_per_frame(segments_per_frame: list[list[Segment]], gt_masks: list[np.ndarray],
                      iou_match: float = 0.5) -> dict:
    """Recall and precision of each frame on its own (the pairing of :func:`segmentation_quality`), and their spread.

    Pooled scores hide how a failure is spread: a recall of 0.9 can be every frame missing one object in
    ten, or one frame in ten missing all. Returns a dict:

    - ``recall``, ``precision``: (n_frames,) float arrays, NaN for a frame without instances (recall) or
      without predictions (precision);
    - ``recall_median``, ``recall_p10``, ``precision_median``, ``precision_p10``: the median and 10th
      percentile over the frames where each is defined (NaN if none);
    - ``all_found``: the share of frames with instances in which every instance was matched;
    - ``all_matched``: the share of frames with predictions in which every prediction was matched.
    """
    if len(segments_per_frame) != len(gt_masks):
        raise ValueError(f"{len(segments_per_frame)} frames of segments but {len(gt_masks)} ground-truth masks")
    per_frame = [segmentation_quality([segments], [gt_mask], iou_match)
                 for segments, gt_mask in zip(segments_per_frame, gt_masks)]
    recall = np.array([q["recall"] for q in per_frame], dtype=np.float64)
    precision = np.array([q["precision"] for q in per_frame], dtype=np.float64)
    return {"recall": recall, "precision": precision, **per_frame_summary(recall, precision)}


def per_frame_summary(recall: np.ndarray, precision: np.ndarray) -> dict:
    """The summary keys of :func:`quality_per_frame` from its per-frame arrays (e.g. of several chunks of
    frames, concatenated)."""
    recall, precision = np.asarray(recall, dtype=np.float64), np.asarray(precision, dtype=np.float64)

    def spread(values: np.ndarray, q: float) -> float:
        defined = values[~np.isnan(values)]
        return float(np.percentile(defined, q)) if len(defined) else float("nan")

    def share_of_ones(values: np.ndarray) -> float:
        defined = values[~np.isnan(values)]
        return float(np.mean(defined == 1.0)) if len(defined) else float("nan")

    return {"recall_median": spread(recall, 50), "recall_p10": spread(recall, 10),
            "precision_median": spread(precision, 50), "precision_p10": spread(precision, 10),
            "all_found": share_of_ones(recall), "all_matched": share_of_ones(precision)}


#: Object-size bins of :func:`quality_by_size`: mask area as a fraction of the image, [low, high).
SIZE_BINS = {"small": (0.0, 0.01), "medium": (0.01, 0.05), "large": (0.05, 1.01)}


def quality_by_size(segments_per_frame: list[list[Segment]], gt_masks: list[np.ndarray],
                    iou_match: float = 0.5, bins: dict[str, tuple[float, float]] = SIZE_BINS) -> dict:
    """Recall, precision and mean matched IoU per object size, with the pairing of :func:`segmentation_quality`.

    A ground-truth instance falls in the bin of its visible area (fraction of the frame's pixels), a
    predicted segment in the bin of its own area. Returns {bin: {"n_gt", "n_pred", "n_gt_matched",
    "n_pred_matched", "recall", "precision", "mean_iou"}}; recall counts the bin's instances that are matched,
    precision the bin's predictions that are, mean_iou is over the bin's matched instances.
    """
    out = {name: {"n_gt": 0, "n_pred": 0, "gt_matched": 0, "pred_matched": 0, "iou": []} for name in bins}

    def bin_of(fraction: float) -> str | None:
        return next((n for n, (lo, hi) in bins.items() if lo <= fraction < hi), None)

    for segments, gt_mask in zip(segments_per_frame, gt_masks):
        inter, gt_area, pred_area = _frame_overlaps(segments, gt_mask)
        size = gt_mask.size
        gt_bin = [bin_of(a / size) for a in gt_area]
        pred_bin = [bin_of(a / size) for a in pred_area]
        for b in gt_bin:
            out[b]["n_gt"] += 1
        for b in pred_bin:
            out[b]["n_pred"] += 1
        for r, c, v in _matched_pairs(inter, gt_area, pred_area, iou_match):
            out[gt_bin[r]]["gt_matched"] += 1
            out[gt_bin[r]]["iou"].append(v)
            out[pred_bin[c]]["pred_matched"] += 1
    return {name: {"n_gt": v["n_gt"], "n_pred": v["n_pred"], "n_gt_matched": v["gt_matched"],
                   "n_pred_matched": v["pred_matched"], "recall": _rate(v["gt_matched"], v["n_gt"]),
                   "precision": _rate(v["pred_matched"], v["n_pred"]),
                   "mean_iou": float(np.mean(v["iou"])) if v["iou"] else float("nan")}
            for name, v in out.items()}


def combine_by_size(parts: list[dict]) -> dict | None:
    """Pool several :func:`quality_by_size` results (of successive chunks of frames) into the result over all
    their frames; None for no parts."""
    if not parts:
        return None
    out = {}
    for name in parts[0]:
        bins = [p[name] for p in parts]
        counts = {k: sum(b[k] for b in bins) for k in ("n_gt", "n_pred", "n_gt_matched", "n_pred_matched")}
        iou_sum = sum(b["mean_iou"] * b["n_gt_matched"] for b in bins if b["n_gt_matched"])
        out[name] = {**counts, "recall": _rate(counts["n_gt_matched"], counts["n_gt"]),
                     "precision": _rate(counts["n_pred_matched"], counts["n_pred"]),
                     "mean_iou": iou_sum / counts["n_gt_matched"] if counts["n_gt_matched"] else float("nan")}
    return out


#: Outline colours of :func:`failure_tile` (RGB): a matched prediction, an unmatched one, a missed object.
MATCHED, UNMATCHED, MISSED = (0, 255, 0), (255, 0, 0), (255, 255, 0)


def frame_errors(segments: list[Segment], gt_mask: np.ndarray, iou_match: float = 0.5) -> tuple[int, int]:
    """(missed objects, unmatched predictions) of one frame, with the pairing of :func:`segmentation_quality`."""
    inter, gt_area, pred_area = _frame_overlaps(segments, gt_mask)
    n_matched = len(_matched_pairs(inter, gt_area, pred_area, iou_match))
    return len(gt_area) - n_matched, len(pred_area) - n_matched


def failure_tile(color: np.ndarray, segments: list[Segment], gt_mask: np.ndarray,
                 iou_match: float = 0.5) -> np.ndarray:
    """A picture of one frame's segmentation against its ground truth: (H, 2W + 4, 3) uint8 RGB.

    Left, the ground-truth instances filled over the darkened frame; right, the predicted masks filled, each
    outlined in MATCHED or UNMATCHED colour, and every ground-truth object no prediction matched outlined in
    MISSED colour. Fill colours are seeded, so the same frame gives the same picture.
    """
    ids = np.unique(gt_mask)
    truths = [gt_mask == i for i in ids[ids > 0]]
    predictions = []
    for s in segments:
        full = np.zeros(gt_mask.shape, bool)
        x0, y0, x1, y1 = s.box
        full[y0:y1, x0:x1] = s.mask
        predictions.append(full)
    inter, gt_area, pred_area = _frame_overlaps(segments, gt_mask)
    pairs = _matched_pairs(inter, gt_area, pred_area, iou_match)
    matched_gt, matched_pred = {r for r, _, _ in pairs}, {c for _, c, _ in pairs}
    palette = np.random.default_rng(0).integers(60, 256, (256, 3))

    def filled(masks: list[np.ndarray]) -> np.ndarray:
        tile = (np.asarray(color, np.float64) * 0.4).astype(np.uint8)
        for k, m in enumerate(masks):
            tile[m] = (0.5 * tile[m] + 0.5 * palette[k % 256]).astype(np.uint8)
        return tile

    def outline(m: np.ndarray) -> np.ndarray:
        return m & ~cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)

    left, right = filled(truths), filled(predictions)
    for k, m in enumerate(predictions):
        right[outline(m)] = MATCHED if k in matched_pred else UNMATCHED
    for r, m in enumerate(truths):
        if r not in matched_gt:
            right[outline(m)] = MISSED
    return np.hstack([left, np.full((gt_mask.shape[0], 4, 3), 255, np.uint8), right])


class WorstFrames:
    """The ``n`` frames with the most segmentation errors (missed objects + unmatched predictions), at most one
    per video (the worst frames of a video are its neighbours and show the same failure), as failure tiles.

    Frames without an error are never kept; of equal counts the earlier frame stays. Only a frame that enters
    the list is drawn.
    """

    def __init__(self, n: int = 3, iou_match: float = 0.5):
        self.n, self.iou_match = n, iou_match
        self._kept: dict[str, tuple[int, dict, np.ndarray]] = {}   # video id -> (arrival, caption, tile)
        self._arrivals = 0

    def add(self, video_id: str, frame_index: int, color: np.ndarray, segments: list[Segment],
            gt_mask: np.ndarray) -> None:
        self._arrivals += 1
        missed, unmatched = frame_errors(segments, gt_mask, self.iou_match)
        errors = missed + unmatched
        if errors == 0 or self.n <= 0:
            return
        if video_id in self._kept:
            if errors <= self._kept[video_id][1]["errors"]:
                return
        elif len(self._kept) >= self.n:
            weakest = min(self._kept, key=lambda v: (self._kept[v][1]["errors"], -self._kept[v][0]))
            if errors <= self._kept[weakest][1]["errors"]:
                return
            del self._kept[weakest]
        caption = {"video": video_id, "frame": int(frame_index), "errors": errors, "missed": missed,
                   "unmatched": unmatched}
        self._kept[video_id] = (self._arrivals, caption, failure_tile(color, segments, gt_mask, self.iou_match))

    def frames(self) -> list[tuple[dict, np.ndarray]]:
        """(caption {video, frame, errors, missed, unmatched}, tile) of each kept frame, the most errors first."""
        kept = sorted(self._kept.values(), key=lambda item: (-item[1]["errors"], item[0]))
        return [(caption, tile) for _, caption, tile in kept]
