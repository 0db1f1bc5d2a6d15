"""The projection Gamma, its triplet losses and the seeded SGD loop that trains it.

Gamma = Linear(d, 512) -> ReLU -> Linear(512, 128), as in the paper. Only
Gamma is trained; the generic features Phi stay fixed.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from common.types import Triplets
from common.validation import check_features
from services.trainer.params import TrainParams  # noqa: F401  (its home is params.py: no torch to import it)


class Projection(nn.Module):
    """Gamma: (n, in_dim) features -> (n, out_dim) embeddings.

    The input is standardised with a fixed ``mean`` and ``scale`` (buffers,
    saved with the weights) so that the margin means the same thing whatever
    the backbone's feature scale.
    """

    def __init__(self, in_dim: int = 1280, hidden_dim: int = 512, out_dim: int = 128):
        super().__init__()
        self.first = nn.Linear(in_dim, hidden_dim)
        self.second = nn.Linear(hidden_dim, out_dim)
        self.register_buffer("mean", torch.zeros(in_dim))
        self.register_buffer("scale", torch.ones(()))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.second(torch.relu(self.first((features - self.mean) / self.scale)))

    def set_input_statistics(self, features: np.ndarray) -> None:
        """Centre on the features' mean and scale so the mean squared norm is 1."""
        x = torch.from_numpy(features)
        self.mean.copy_(x.mean(dim=0))
        self.scale.copy_((x - self.mean).pow(2).sum(dim=1).mean().sqrt().clamp_min(1e-12))

    def init_pca(self, features: np.ndarray) -> None:
        """Start as the PCA projection onto the top out_dim components.

        Hidden units 0..out_dim-1 carry +P x and out_dim..2*out_dim-1 carry -P x;
        since relu(u) - relu(-u) = u, the second layer recovers P x exactly.
        Training then starts from the pretrained geometry instead of a random
        map (which a margin of 10 from scratch partly destroys). The remaining
        hidden units keep PyTorch's default initialisation with zero output
        weight, free to be used by training.
        """
        out_dim, hidden_dim = self.second.out_features, self.first.out_features
        if hidden_dim < 2 * out_dim:
            raise ValueError(f"PCA initialisation needs hidden_dim >= 2 * out_dim, got {hidden_dim}, {out_dim}")
        x = (torch.from_numpy(features) - self.mean) / self.scale
        k = min(out_dim, x.shape[0], x.shape[1])
        _, _, v = torch.linalg.svd(x, full_matrices=False)
        components = torch.zeros(out_dim, x.shape[1])
        components[:k] = v[:k]
        with torch.no_grad():
            self.first.weight[:out_dim] = components
            self.first.weight[out_dim:2 * out_dim] = -components
            self.first.bias[:2 * out_dim] = 0.0
            self.second.weight.zero_()
            self.second.weight[:, :out_dim] = torch.eye(out_dim)
            self.second.weight[:, out_dim:2 * out_dim] = -torch.eye(out_dim)
            self.second.bias.zero_()


def soft_triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                      confidence: torch.Tensor, alpha: float = 10.0) -> torch.Tensor:
    """The paper's soft loss, per triplet: max(||a - p|| - ||a - n|| + alpha * conf, 0).

    Inputs are (n, k) embeddings and (n,) confidences; returns (n,) losses.
    ``triplet_loss`` is the special case conf = 1.
    """
    d_pos = torch.linalg.vector_norm(anchor - positive, dim=1)
    d_neg = torch.linalg.vector_norm(anchor - negative, dim=1)
    return torch.clamp(d_pos - d_neg + alpha * confidence, min=0.0)


def triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor,
                 margin: float = 10.0) -> torch.Tensor:
    """Standard triplet loss max(||a - p|| - ||a - n|| + margin, 0), per triplet."""
    return soft_triplet_loss(anchor, positive, negative, torch.ones(len(anchor)), margin)


def false_negatives(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor) -> torch.Tensor:
    """(n,) bool: the negative lies closer to the anchor than the positive (the embeddings as they stand, no
    gradient). The complement walk draws a negative of the anchor's own category about once in K; once Gamma has
    learnt from the clean positives, such a negative tends to sit nearer than the positive (false-negative
    cancellation, as in Huynh et al. 2022 for contrastive learning)."""
    with torch.no_grad():
        return (torch.linalg.vector_norm(anchor - negative, dim=1)
                < torch.linalg.vector_norm(anchor - positive, dim=1))


def new_projection(features: np.ndarray, params: TrainParams) -> Projection:
    """A seeded Gamma with input statistics (and PCA start) taken from ``features``."""
    if params.init not in ("pca", "random"):
        raise ValueError(f"init must be 'pca' or 'random', got {params.init!r}")
    torch.manual_seed(params.seed)
    model = Projection(features.shape[1], params.hidden_dim, params.out_dim)
    model.set_input_statistics(features)
    if params.init == "pca":
        model.init_pca(features)
    return model


class TrainingInterrupted(Exception):
    """``should_stop`` said stop before training finished; the model is left part-trained."""


def train_steps(model: Projection, features: np.ndarray, triplets: Triplets, params: TrainParams,
                optimizer: torch.optim.Optimizer | None = None,
                should_stop: Callable[[], bool] | None = None) -> tuple[torch.optim.Optimizer, list[float]]:
    """Train ``model`` in place on mask triplets (indices into ``features``).

    Returns the optimiser (to continue training later, as the live trainer
    does) and the mean loss of each epoch. ``should_stop`` is asked before
    every mini-batch (a service being stopped); when it answers True,
    :class:`TrainingInterrupted` is raised.
    """
    if params.loss not in ("soft", "standard"):
        raise ValueError(f"loss must be 'soft' or 'standard', got {params.loss!r}")
    if len(triplets) == 0:
        raise ValueError("no triplets to train on")
    features = check_features(features)
    conf = np.asarray(triplets.confidence, dtype=np.float32)
    if not np.all(np.isfinite(conf)) or conf.min() < 0 or conf.max() > 1:
        raise ValueError("triplet confidences must be finite and in [0, 1]")
    x = torch.from_numpy(features)
    a, p, n = (torch.from_numpy(np.asarray(t, dtype=np.int64)) for t in
               (triplets.anchor, triplets.positive, triplets.negative))
    c = torch.from_numpy(conf) if params.loss == "soft" else torch.ones(len(conf))
    if optimizer is None:
        optimizer = torch.optim.SGD(model.parameters(), lr=params.lr, momentum=params.momentum,
                                    weight_decay=params.weight_decay)
    generator = torch.Generator().manual_seed(params.seed)
    # false negatives are judged by Gamma itself, so only once it has trained for half the run (from the first
    # epoch, it also dropped true hard negatives: -3.6 ACC on fruits360, -2.2 on the turntable)
    cancel_from = params.epochs // 2 if params.cancel_false_negatives else params.epochs
    model.train()
    history = []
    for epoch in range(params.epochs):
        order = torch.randperm(len(a), generator=generator)
        total = 0.0
        for start in range(0, len(order), params.batch_size):
            if should_stop is not None and should_stop():
                raise TrainingInterrupted(f"stopped after {len(history)} of {params.epochs} epochs")
            batch = order[start:start + params.batch_size]
            ea, ep, en = model(x[a[batch]]), model(x[p[batch]]), model(x[n[batch]])
            losses = soft_triplet_loss(ea, ep, en, c[batch], params.alpha)
            if epoch >= cancel_from:
                losses = losses * ~false_negatives(ea, ep, en)
            loss = losses.mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(batch)
        history.append(total / len(order))
    model.eval()
    return optimizer, history


def train_projection(features: np.ndarray, triplets: Triplets, params: TrainParams = TrainParams()
                     ) -> tuple[Projection, list[float]]:
    """A new Gamma trained on ``triplets``; returns it and the per-epoch mean loss."""
    features = check_features(features)
    model = new_projection(features, params)
    _, history = train_steps(model, features, triplets, params)
    return model, history


def embed(model: Projection, features: np.ndarray, batch_size: int = 8192) -> np.ndarray:
    """Gamma(Phi) as a float32 (n, out_dim) array."""
    features = check_features(features)
    model.eval()
    out = []
    with torch.inference_mode():
        for start in range(0, len(features), batch_size):
            out.append(model(torch.from_numpy(features[start:start + batch_size])).numpy())
    return np.concatenate(out).astype(np.float32)
