"""Two deep-clustering baselines of the paper's Table I, on fixed feature vectors.

Both take the same generic features Phi (n, d) that every other method sees,
are seeded (torch and numpy) and return one category label per mask, so
they slot into the evaluation next to features + k-means.

- :func:`dec_labels`: DEC, Xie, Girshick & Farhadi, "Unsupervised Deep
  Embedding for Clustering Analysis", ICML 2016.
- :func:`deepcluster_labels`: DeepCluster, Caron, Bojanowski, Joulin & Douze,
  "Deep Clustering for Unsupervised Learning of Visual Features", ECCV 2018.

What we adapted, because the originals learn from pixels on 60,000+ images
and here the input is a few thousand 1280-d CNN feature vectors:

- DEC: the encoder is d-500-500-2000-10 in the paper; here d-512-256-10
  (``DecParams.hidden``/``embed_dim``), trained as one autoencoder end to end
  with Adam and MSE (the paper pretrains greedily layer by layer with
  dropout, then fine-tunes; with features this small a joint fit converges
  in a few seconds and layer-wise pretraining brought nothing). Input: the
  features centred and scaled to unit mean squared norm. The clustering
  stage is the paper's: Student-t soft assignment
  q_ij = (1 + ||z_i - mu_j||^2)^-1 / sum_j' (...), target
  p_ij = (q_ij^2 / f_j) / sum_j' (q_ij'^2 / f_j') with f_j = sum_i q_ij,
  KL(P || Q) minimised over encoder and centroids, P recomputed every
  ``update_interval`` steps, stopping when fewer than ``tol`` of the labels
  change between two target updates; centroids start from k-means (20
  restarts as in the paper) on the pretrained embedding.
- DeepCluster: the convnet is replaced by the projection MLP d-512-128 of
  the paper's Gamma (ReLU between), started from PCA like Gamma so both see
  the same geometry at step 0. Each epoch: embed all masks, PCA-reduce and
  L2-normalise the embedding (the paper also whitens, to 256 dims; here at
  most ``pca_dim`` = 32 dims and no whitening by default: whitening gives
  the many low-variance directions of pooled CNN features the same weight
  as the top ones, and on fruits360 it lowered plain k-means on the
  features from 49 to 39-42 % ACC), k-means with K clusters (the paper over-clusters ImageNet
  with k = 10,000; we use the K we are asked for), then train the MLP plus a
  freshly initialised linear classifier for one epoch with cross-entropy on
  the pseudo-labels, drawing masks uniformly over clusters (the paper's
  class-balanced sampling, which keeps one big cluster from absorbing
  everything). An empty cluster cannot arise from scikit-learn's k-means,
  so the paper's empty-cluster reassignment is not needed. Final labels:
  k-means with K on the (whitened, normalised) final embedding.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from sklearn.cluster import KMeans
from torch import nn

from common.validation import check_features


def _standardised(features: np.ndarray) -> torch.Tensor:
    """Centre, then scale so the mean squared norm is 1 (as Gamma's input)."""
    x = features.astype(np.float64)
    x = x - x.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum(x * x, axis=1)))
    return torch.from_numpy((x / max(scale, 1e-12)).astype(np.float32))


def _check(features: np.ndarray, n_categories: int) -> np.ndarray:
    features = check_features(features)
    if not 1 <= n_categories <= len(features):
        raise ValueError(f"cannot form {n_categories} categories from {len(features)} masks")
    return features


@dataclass
class DecParams:
    """DEC's settings (see the module docstring for what differs from the paper).

    hidden, embed_dim : encoder widths d-hidden...-embed_dim (paper: 500-500-2000, 10).
    pretrain_epochs, pretrain_lr : autoencoder fit (Adam, full data per epoch in batches).
    lr, momentum : SGD of the KL stage (paper: 0.01, 0.9).
    batch_size : paper 256.
    update_interval : steps between recomputations of the target P.
    max_steps : upper bound on KL steps.
    tol : stop when fewer than this fraction of labels change (paper: 0.1 %).
    """

    hidden: tuple[int, ...] = (512, 256)
    embed_dim: int = 10
    pretrain_epochs: int = 30
    pretrain_lr: float = 1e-3
    lr: float = 0.01
    momentum: float = 0.9
    batch_size: int = 256
    update_interval: int = 20
    max_steps: int = 500
    tol: float = 0.001


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def student_t_assignment(z: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """DEC's q_ij = (1 + ||z_i - mu_j||^2)^-1, normalised over j (Student-t, one degree of freedom)."""
    q = 1.0 / (1.0 + torch.cdist(z, centroids).pow(2))
    return q / q.sum(dim=1, keepdim=True)


def target_distribution(q: torch.Tensor) -> torch.Tensor:
    """DEC's p_ij = (q_ij^2 / f_j) / sum_j' (q_ij'^2 / f_j'), f_j = sum_i q_ij."""
    weight = q.pow(2) / q.sum(dim=0, keepdim=True)
    return weight / weight.sum(dim=1, keepdim=True)


def dec_labels(features: np.ndarray, n_categories: int, seed: int = 0, params: DecParams = DecParams()
               ) -> np.ndarray:
    """(n,) DEC cluster of every row of ``features`` (n, d), in [0, n_categories)."""
    features = _check(features, n_categories)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x = _standardised(features)
    n, d = x.shape
    sizes = [d, *params.hidden, params.embed_dim]
    encoder, decoder = _mlp(sizes), _mlp(sizes[::-1])
    # stage 1: autoencoder
    optimiser = torch.optim.Adam([*encoder.parameters(), *decoder.parameters()], lr=params.pretrain_lr)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(params.pretrain_epochs):
        for batch in torch.randperm(n, generator=generator).split(params.batch_size):
            loss = (decoder(encoder(x[batch])) - x[batch]).pow(2).sum(dim=1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    # stage 2: KL self-training from k-means centroids
    with torch.no_grad():
        z = encoder(x)
    km = KMeans(n_clusters=n_categories, n_init=20, random_state=seed).fit(z.numpy())
    centroids = nn.Parameter(torch.from_numpy(km.cluster_centers_.astype(np.float32)))
    optimiser = torch.optim.SGD([*encoder.parameters(), centroids], lr=params.lr, momentum=params.momentum)
    previous = km.labels_.astype(np.int64)
    p = None
    for step in range(params.max_steps):
        if step % params.update_interval == 0:
            with torch.no_grad():
                q = student_t_assignment(encoder(x), centroids)
            labels = q.argmax(dim=1).numpy()
            changed = float(np.mean(labels != previous))
            previous = labels
            if step > 0 and changed < params.tol:
                break
            p = target_distribution(q)
        batch = torch.from_numpy(rng.choice(n, min(params.batch_size, n), replace=False))
        q_batch = student_t_assignment(encoder(x[batch]), centroids)
        loss = torch.nn.functional.kl_div(q_batch.clamp_min(1e-12).log(), p[batch], reduction="batchmean")
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        return student_t_assignment(encoder(x), centroids).argmax(dim=1).numpy().astype(np.int64)


@dataclass
class DeepClusterParams:
    """DeepCluster's settings (see the module docstring for what differs from the paper).

    hidden_dim, out_dim : the MLP d-hidden-out (Gamma's 512 and 128).
    epochs : clustering / training rounds (one k-means and one epoch each).
    steps_per_epoch : class-balanced mini-batches per epoch (default: n / batch_size).
    lr, momentum, weight_decay : SGD (paper: 0.05, 0.9, 1e-5).
    pca_dim, whiten : the embedding is projected on at most this many principal axes (whitened
        if ``whiten``) and L2-normalised before k-means.
    kmeans_n_init : restarts of each k-means.
    """

    hidden_dim: int = 512
    out_dim: int = 128
    epochs: int = 20
    steps_per_epoch: int | None = None
    batch_size: int = 256
    lr: float = 0.05
    momentum: float = 0.9
    weight_decay: float = 1e-5
    pca_dim: int = 32
    whiten: bool = False
    kmeans_n_init: int = 3


def _whitened(z: np.ndarray, dim: int, whiten: bool = True) -> np.ndarray:
    """PCA to at most ``dim`` components, whitened if asked, rows L2-normalised (DeepCluster's preprocessing)."""
    z = z.astype(np.float64) - z.mean(axis=0)
    u, s, _ = np.linalg.svd(z, full_matrices=False)
    k = int(min(dim, np.sum(s > s[0] * 1e-6)))
    w = u[:, :k] * (np.sqrt(len(z)) if whiten else s[:k])  # whitened: unit variance per component
    return w / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)


def deepcluster_labels(features: np.ndarray, n_categories: int, seed: int = 0,
                       params: DeepClusterParams = DeepClusterParams()) -> np.ndarray:
    """(n,) DeepCluster label of every row of ``features`` (n, d), in [0, n_categories)."""
    features = _check(features, n_categories)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x = _standardised(features)
    n, d = x.shape
    mlp = _mlp([d, params.hidden_dim, params.out_dim])
    # PCA start (as Gamma): first layer carries +P x and -P x, the second recovers P x
    k = min(params.out_dim, n, d)
    _, _, v = torch.linalg.svd(x, full_matrices=False)
    with torch.no_grad():
        first, second = mlp[0], mlp[2]
        if params.hidden_dim >= 2 * params.out_dim:
            first.weight[:k] = v[:k]
            first.weight[k:2 * k] = -v[:k]
            first.bias[:2 * k] = 0.0
            second.weight.zero_()
            second.weight[:k, :k] = torch.eye(k)
            second.weight[:k, k:2 * k] = -torch.eye(k)
            second.bias.zero_()
    steps = params.steps_per_epoch or max(1, n // params.batch_size)
    for epoch in range(params.epochs):
        with torch.no_grad():
            z = mlp(x).numpy()
        pseudo = KMeans(n_clusters=n_categories, n_init=params.kmeans_n_init,
                        random_state=seed + epoch).fit_predict(_whitened(z, params.pca_dim, params.whiten))
        # class-balanced sampling: each mask drawn with probability 1 / (K * |its cluster|)
        sizes = np.bincount(pseudo, minlength=n_categories)
        weights = 1.0 / sizes[pseudo]
        weights /= weights.sum()
        classifier = nn.Linear(params.out_dim, n_categories)  # fresh every epoch, as in the paper
        optimiser = torch.optim.SGD([*mlp.parameters(), *classifier.parameters()], lr=params.lr,
                                    momentum=params.momentum, weight_decay=params.weight_decay)
        targets = torch.from_numpy(pseudo.astype(np.int64))
        for _ in range(steps):
            batch = torch.from_numpy(rng.choice(n, params.batch_size, replace=True, p=weights))
            loss = nn.functional.cross_entropy(classifier(mlp(x[batch])), targets[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        z = mlp(x).numpy()
    return KMeans(n_clusters=n_categories, n_init=10, random_state=seed).fit_predict(
        _whitened(z, params.pca_dim, params.whiten)).astype(np.int64)
