"""Scoring live labels against a recording's ground truth (evaluation only; no Zenoh here).

The live pipeline never sees ground truth. To score its labels, an
evaluation client keeps the closed sequences it saw on the wire (their masks
say which pixels each label covers), reads the ground truth of the same
frames from the recording, and gives every mask the category of the
instance under it (``assign_instances``, as offline). Scores are the
offline metrics: per mask (as rws eval reports) and per sequence.
"""
from __future__ import annotations

import numpy as np

from common.metrics import clustering_scores
from common.recording import iter_recording
from common.types import Sequence
from common.wire import LabelTable
from services.segmenter.quality import assign_instances


def mask_categories(recording: str, sequences: list[Sequence]) -> dict[str, np.ndarray]:
    """Ground-truth category of every mask of each sequence (-1 where no annotated object is under it)."""
    wanted = {(s.video_id, seg.frame_index) for s in sequences for seg in s.segments}
    truth = {}
    for frame, gt in iter_recording(recording):
        if gt is not None and (frame.video_id, frame.index) in wanted:
            truth[(frame.video_id, frame.index)] = gt
    out = {}
    for sequence in sequences:
        categories = []
        for segment in sequence.segments:
            gt = truth.get((sequence.video_id, segment.frame_index))
            instance = assign_instances(segment, gt.instance_mask) if gt is not None else 0
            categories.append(gt.instance_category.get(instance, -1) if instance > 0 else -1)
        out[sequence.sequence_id] = np.array(categories, dtype=np.int64)
    return out


def live_scores(table: LabelTable, categories: dict[str, np.ndarray]) -> dict:
    """ACC (%), ARI, NMI of the table's mask labels over annotated masks, and sequence-level ACC (%).

    Needs a table fetched with masks=true. Sequences of the table missing
    from ``categories`` are counted in ``unscored_sequences``.
    """
    if table.mask_labels is None:
        raise ValueError("the label table has no mask labels: query it with masks=true")
    starts = np.concatenate([[0], np.cumsum(table.mask_counts)[:-1]]).astype(np.int64)
    truth, predicted, sequence_truth, sequence_predicted, unscored = [], [], [], [], 0
    for i, sequence_id in enumerate(table.sequence_ids):
        cats = categories.get(sequence_id)
        if cats is None or len(cats) != table.mask_counts[i]:
            unscored += 1
            continue
        labels = table.mask_labels[starts[i]:starts[i] + table.mask_counts[i]]
        keep = cats >= 0
        truth.append(cats[keep])
        predicted.append(labels[keep])
        if keep.any():
            sequence_truth.append(np.bincount(cats[keep]).argmax())
            sequence_predicted.append(table.labels[i])
    if not sequence_truth:
        raise ValueError("no labelled sequence covers an annotated object")
    scores = clustering_scores(np.concatenate(truth), np.concatenate(predicted))
    scores["sequence_acc"] = clustering_scores(np.array(sequence_truth), np.array(sequence_predicted))["acc"]
    scores.update(scored_masks=int(sum(len(t) for t in truth)), scored_sequences=len(sequence_truth),
                  unscored_sequences=unscored)
    return scores
