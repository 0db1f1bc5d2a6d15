"""Training Gamma as triplet batches arrive, for the live trainer (no Zenoh here).

The trainer keeps the features of every closed sequence (a triplet names its
masks as sequence id + offset), builds Gamma with the offline
``new_projection`` from the features it holds when the first batch comes,
and continues training it with the offline ``train_steps`` and one
persistent SGD optimiser, batch after batch. Each batch's shuffling is
seeded with the base seed plus the batch number, so a run is reproducible.
A ``fresh`` batch (the grapher's batch on the settled graph) instead starts
a new Gamma from the features held and trains it on that batch alone with
the base seed and all of ``params`` (epochs included): exactly rws eval's
``train_projection``, so the settled live model is the offline recipe
applied to the live graph. The small batches in between are trained
``epochs_per_batch`` passes each (default 5, half of rws eval's 10: at 10
the trainer took so much of a two-core machine that the pipeline's
throughput fell from 80% to 67% of the featurizer alone).
A checkpoint holds the model, the optimiser and the ids of the batches
already trained (so a replay after a restart is not trained twice).
"""
from __future__ import annotations

import copy
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, replace

import numpy as np
import torch

from common.store import FeatureStore
from common.types import Triplets
from common.wire import MODEL_TENSORS, ModelVersion, TripletBatch
from services.trainer.projection import (Projection, TrainingInterrupted, TrainParams, new_projection,
                                         train_steps)

CHECKPOINT_VERSION = 1
CONTINUED_EPOCHS = 5
# Batch ids remembered to refuse replays; a replay older than this many batches would be trained again.
REMEMBERED_BATCHES = 10000


def export_projection(model: Projection, version: int, trained_batches: int, trained_triplets: int,
                      loss: float) -> ModelVersion:
    state = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.state_dict().items()}
    return ModelVersion(version, model.first.in_features, model.first.out_features, model.second.out_features,
                        {k: state[k] for k in MODEL_TENSORS}, trained_batches, trained_triplets, float(loss),
                        time.time())


def load_projection(version: ModelVersion) -> Projection:
    """Gamma with the weights of a received model version."""
    model = Projection(version.in_dim, version.hidden_dim, version.out_dim)
    model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in version.state.items()})
    return model.eval()


class LiveTrainer:
    """Gamma, its optimiser and the feature store; :meth:`train` one batch at a time."""

    def __init__(self, params: TrainParams = TrainParams(), epochs_per_batch: int = CONTINUED_EPOCHS):
        if epochs_per_batch < 1:
            raise ValueError(f"epochs_per_batch must be at least 1, got {epochs_per_batch}")
        self.params = params
        self.epochs_per_batch = epochs_per_batch
        self.store = FeatureStore()
        self.model: Projection | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.version = 0
        self.trained_batches = 0
        self.trained_triplets = 0
        self.last_loss = float("nan")
        self._recent: deque[str] = deque(maxlen=REMEMBERED_BATCHES)

    def already_trained(self, batch_id: str) -> bool:
        return batch_id in self._recent

    def missing(self, batch: TripletBatch) -> list[str]:
        """Sequences the batch's triplets name that the store does not hold (yet)."""
        used = np.unique(np.concatenate([batch.anchor[:, 0], batch.positive[:, 0], batch.negative[:, 0]]))
        return [batch.sequence_ids[i] for i in used if batch.sequence_ids[i] not in self.store]

    def known_part(self, batch: TripletBatch) -> TripletBatch:
        """The batch without the triplets that name a sequence the store does not hold."""
        known = np.array([s in self.store for s in batch.sequence_ids], dtype=bool)
        keep = known[batch.anchor[:, 0]] & known[batch.positive[:, 0]] & known[batch.negative[:, 0]]
        return replace(batch, anchor=batch.anchor[keep], positive=batch.positive[keep], negative=batch.negative[keep],
                       confidence=batch.confidence[keep])

    def train(self, batch: TripletBatch, should_stop: Callable[[], bool] | None = None) -> ModelVersion:
        """Train on one batch (every named sequence must be stored) and return the new version.

        If ``should_stop`` answers True during training, the model and optimiser
        go back to what they were and :class:`TrainingInterrupted` is raised: the
        batch is not counted as trained, so it is trained whole after a restart.
        """
        if len(batch) == 0:
            raise ValueError(f"triplet batch {batch.batch_id!r} is empty")
        missing = self.missing(batch)
        if missing:
            raise ValueError(f"triplet batch {batch.batch_id!r} names {len(missing)} unknown sequences, "
                             f"e.g. {missing[0]!r}")
        rows = [self.store.rows(batch.sequence_ids, getattr(batch, k)) for k in ("anchor", "positive", "negative")]
        features = self.store.features
        before = copy.deepcopy((self.model, self.optimizer))   # together: the optimiser keeps pointing at the model
        if batch.fresh:
            self.model, self.optimizer = None, None
        if self.model is None:
            self.model = new_projection(features, self.params)
        params = self.params if batch.fresh else replace(self.params, seed=self.params.seed + self.trained_batches,
                                                         epochs=self.epochs_per_batch)
        try:
            self.optimizer, history = train_steps(self.model, features, Triplets(*rows, batch.confidence), params,
                                                  self.optimizer, should_stop)
        except TrainingInterrupted:
            self.model, self.optimizer = before
            raise
        self.trained_batches += 1
        self.trained_triplets += len(batch)
        self.last_loss = history[-1]
        self.version += 1
        self._recent.append(batch.batch_id)
        return self.current()

    def current(self) -> ModelVersion:
        if self.model is None:
            raise ValueError("no model yet: nothing was trained")
        return export_projection(self.model, self.version, self.trained_batches, self.trained_triplets,
                                 self.last_loss)

    # ------------------------------------------------------------ checkpoints

    def save(self, path: str, extra: dict | None = None) -> None:
        """Model, optimiser and bookkeeping to ``path`` (atomically); ``extra`` is kept alongside."""
        blob = {"version": CHECKPOINT_VERSION, "params": asdict(self.params),
                "epochs_per_batch": self.epochs_per_batch, "model_version": self.version,
                "trained_batches": self.trained_batches, "trained_triplets": self.trained_triplets,
                "last_loss": self.last_loss, "recent": list(self._recent), "extra": extra or {},
                "dims": None if self.model is None else (self.model.first.in_features, self.model.first.out_features,
                                                         self.model.second.out_features),
                "model": None if self.model is None else self.model.state_dict(),
                "optimizer": None if self.optimizer is None else self.optimizer.state_dict()}
        tmp = f"{path}.tmp"
        torch.save(blob, tmp)
        os.replace(tmp, path)

    def load(self, path: str) -> dict:
        """Resume from a checkpoint (the store is refilled separately); returns its ``extra``."""
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable trainer checkpoint ({exc})") from None
        if not isinstance(blob, dict) or blob.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{path}: not a version-{CHECKPOINT_VERSION} trainer checkpoint")
        self.params = TrainParams(**blob["params"])
        self.epochs_per_batch = blob.get("epochs_per_batch", self.params.epochs)
        self.version, self.trained_batches = blob["model_version"], blob["trained_batches"]
        self.trained_triplets, self.last_loss = blob["trained_triplets"], blob["last_loss"]
        self._recent = deque(blob["recent"], maxlen=REMEMBERED_BATCHES)
        if blob["model"] is not None:
            self.model = Projection(*blob["dims"])
            self.model.load_state_dict(blob["model"])
            self.model.eval()
            self.optimizer = torch.optim.SGD(self.model.parameters(), lr=self.params.lr,
                                             momentum=self.params.momentum, weight_decay=self.params.weight_decay)
            self.optimizer.load_state_dict(blob["optimizer"])
        return blob["extra"]
