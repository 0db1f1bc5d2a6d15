"""The evaluation report: Markdown tables and the paper's three pictures as PNGs."""
from __future__ import annotations

import os

import cv2
import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from rws.evaluate import DEFAULT_METHOD, MATCHING_METHODS, METHODS, MaskSet  # noqa: E402
from services.grapher.builder import SequenceGraph  # noqa: E402
from services.segmenter.quality import MATCHED, MISSED, UNMATCHED  # noqa: E402

METHOD_TITLES = {
    "kmeans": "Features + k-means",
    "tracking": "Tracking",
    "transitive": "Transitive invariance",
    "rws-binary": "Ours (binary graph)",
    "rws-weighted": "Ours (weighted graph)",
    "rws-standard-triplet": "Ours (standard triplet loss)",
    "dec": "DEC",
    "deepcluster": "DeepCluster",
    "features-sequence-spectral": "Phi + mid-level + sequence spectral (no graph)",
    "rws-sequence-spectral": "Ours: agreement graph, Gamma + mid-level, sequence spectral (default)",
}
MATCHING_TITLES = {
    "mean-feature-distance": "Mean feature distance",
    "top-ten-nearest-viewpoints": "Top ten nearest viewpoints",
    "cut-sequence-matching": "Cut sequence matching",
    "viewpoint-matching": "Viewpoint matching (ours)",
}


def format_summary(summary: dict, digits: int) -> str:
    """mean ± std over the seeds; the mean alone for one seed (a spread of one run says nothing)."""
    if len(summary.get("runs", ())) == 1:
        return f"{summary['mean']:.{digits}f}"
    return f"{summary['mean']:.{digits}f} ± {summary['std']:.{digits}f}"


def format_counts(counts: dict) -> str:
    """'12 empty frames, 3 sequences shorter than 8 frames', or 'nothing'."""
    return ", ".join(f"{n} {what}" for what, n in counts.items()) if counts else "nothing"


def segmentation_lines(quality: dict) -> list[str]:
    """The segmentation scores of one mode as text lines: pooled over the frames, then (where the masks were
    collected with them) per object size and the spread over the frames."""
    pooled = {k: v for k, v in quality.items() if not isinstance(v, (dict, list))}
    lines = ["segmentation vs ground truth: " + ", ".join(
        f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in pooled.items())]
    if quality.get("by_size"):
        lines.append("by object size (area < 1% / 1-5% / > 5% of the frame): " + "; ".join(
            f"{name} {b['n_gt']} instances, recall {b['recall']:.3f}, precision {b['precision']:.3f}, "
            f"mean IoU {b['mean_iou']:.3f}" for name, b in quality["by_size"].items()))
    if quality.get("per_frame"):
        f = quality["per_frame"]
        lines.append(f"per frame: recall median {f['recall_median']:.3f} (10th percentile {f['recall_p10']:.3f}), "
                     f"precision median {f['precision_median']:.3f} ({f['precision_p10']:.3f}); every object "
                     f"found in {100 * f['all_found']:.0f}% of frames, every mask matched in "
                     f"{100 * f['all_matched']:.0f}%")
    if quality.get("failures"):
        lines.append("frames with the most errors (drawn in segmentation-failures-*.png): " + "; ".join(
            f"{c['video']} #{c['frame']}: {c['missed']} objects missed, {c['unmatched']} masks unmatched"
            for c in quality["failures"]))
    return lines


def format_timings(timings: dict) -> str:
    """Seconds per step with readable names: 'graph 1.2 s, Ours (weighted graph) 17.9 s per run, ...'."""
    parts = []
    for key, seconds in timings.items():
        name = key[:-2] if key.endswith("_s") else key
        title = METHOD_TITLES.get(name)
        parts.append(f"{title} {seconds:.1f} s per run" if title else f"{name.replace('_', ' ')} {seconds:.1f} s")
    return ", ".join(parts)


def markdown_report(results: dict, pictures: dict[str, list[str]]) -> str:
    """The report's Markdown text from the results JSON and the picture paths per mode."""
    lines = [f"# rws evaluation: {os.path.basename(results['recording'])}", "",
             f"Seeds: {results['seeds']}; K = {results['n_categories']} categories; "
             f"features: {results['extractor']}.", ""]
    modes = list(results["modes"])
    for mode in modes:
        categories = results["modes"][mode].get("categories") or {}
        if categories.get("estimated"):
            lines += [f"K estimated ({mode} segmentation), per seed: {categories['estimated']} "
                      f"(true: {categories['true']}).", ""]
    lines += ["## Table I: clustering of masks (ACC %, ARI, NMI; mean ± std over seeds)", ""]
    header = "| method | " + " | ".join(f"{m} ACC | {m} ARI | {m} NMI" for m in modes) + " |"
    lines += [header, "|" + "---|" * (1 + 3 * len(modes))]
    for method in METHODS:
        cells = []
        for mode in modes:
            s = results["modes"][mode]["methods"].get(method)
            cells += ["–"] * 3 if s is None else [format_summary(s["acc"], 1), format_summary(s["ari"], 3), format_summary(s["nmi"], 3)]
        lines.append(f"| {METHOD_TITLES[method]} | " + " | ".join(cells) + " |")
    lines += ["", "## Table II: sequence matching (best f_0.5)", "",
              "| matching method | " + " | ".join(modes) + " |", "|" + "---|" * (1 + len(modes))]
    for method in MATCHING_METHODS:
        cells = [f"{results['modes'][m]['matching'][method]['f_beta']:.3f}"
                 if method in results["modes"][m]["matching"] else "–" for m in modes]
        lines.append(f"| {MATCHING_TITLES[method]} | " + " | ".join(cells) + " |")
    lines += ["", "## Data and segmentation", ""]
    for mode in modes:
        r = results["modes"][mode]
        lines.append(f"- {mode}: {r['n_masks']} masks in {r['n_sequences']} sequences of {r['n_videos']} videos"
                     f" ({r['n_scored']} scored); skipped: {format_counts(r['skipped'])}")
        if r.get("segmentation"):
            lines += [f"  - {line}" for line in segmentation_lines(r["segmentation"])]
    lines += ["", "## Timings (seconds)", ""]
    for mode in modes:
        t = results["modes"][mode]["timings"]
        lines.append(f"- {mode}: " + format_timings(t))
    lines.append("")
    for mode, paths in pictures.items():
        lines += [f"## Pictures ({mode} segmentation)", ""]
        lines += [f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in paths]
        lines.append("")
    return "\n".join(lines)


def classical_mds(distance: np.ndarray, n_components: int = 2) -> np.ndarray:
    """Torgerson's classical MDS: (n, n) distances -> (n, n_components) positions.

    Written out (five lines of linear algebra) because scikit-learn's MDS
    changed its parameters between the versions this project accepts.
    """
    d2 = np.asarray(distance, dtype=np.float64) ** 2
    n = len(d2)
    centring = np.eye(n) - np.full((n, n), 1.0 / n)
    gram = -0.5 * centring @ d2 @ centring
    values, vectors = np.linalg.eigh(gram)
    top = np.argsort(values)[::-1][:n_components]
    return vectors[:, top] * np.sqrt(np.clip(values[top], 0.0, None))


def _category_name(category: int, names: list[str] | None) -> str:
    if category < 0:
        return "no ground truth"
    return names[category] if names and category < len(names) else f"category {category}"


def draw_graph(graph: SequenceGraph, sequence_category: np.ndarray, path: str, edges_per_node: int = 3,
               category_names: list[str] | None = None) -> None:
    """The similarity graph: nodes laid out by classical MDS on W-, coloured by true category (named in the
    legend); each node's strongest edges drawn, false ones (between categories) dashed red."""
    from matplotlib.lines import Line2D
    n = len(sequence_category)
    layout = classical_mds(graph.distance)
    fig, ax = plt.subplots(figsize=(10, 9))
    w = graph.weights
    drawn = set()
    for i in range(n):
        for j in np.argsort(-w[i])[:edges_per_node]:
            if w[i, j] <= 0 or (min(i, j), max(i, j)) in drawn:
                continue
            drawn.add((min(i, j), max(i, j)))
            false = sequence_category[i] != sequence_category[j]
            ax.plot(*layout[[i, j]].T, color="red" if false else "tab:blue", lw=0.8 if false else 0.6,
                    ls="--" if false else "-", alpha=0.8, zorder=1)
    cmap = plt.get_cmap("tab20")
    ax.scatter(*layout.T, c=[cmap(int(c) % 20) for c in sequence_category], s=160, edgecolors="k", zorder=2)
    for (x, y), c in zip(layout, sequence_category):
        ax.text(x, y, str(int(c)), ha="center", va="center", fontsize=8, zorder=3)
    handles = [Line2D([], [], marker="o", ls="", markerfacecolor=cmap(int(c) % 20), markeredgecolor="k",
                      markersize=9, label=f"{int(c)}: {_category_name(int(c), category_names)}")
               for c in np.unique(sequence_category)]
    handles += [Line2D([], [], color="tab:blue", lw=1, label="edge within a category"),
                Line2D([], [], color="red", ls="--", lw=1, label="edge between categories (false)")]
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    n_false = sum(sequence_category[i] != sequence_category[j] for i, j in drawn)
    ax.set_title(f"Similarity graph: {n} sequences (node = sequence, colour = true category), "
                 f"{len(drawn)} strongest edges, {n_false} false", fontsize=10)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_clusters(masks: MaskSet, labels: np.ndarray, path: str, per_cluster: int = 12, seed: int = 0,
                  method: str = DEFAULT_METHOD, category_names: list[str] | None = None) -> None:
    """A row of example masks per cluster that ``method`` found, each row named by the true category it maps
    to (Hungarian matching); a red frame marks a mask of another true category."""
    scored = masks.category >= 0
    clusters = np.unique(labels)
    cats = np.unique(masks.category[scored])
    cluster_to_category: dict[int, int] = {}
    if len(cats):
        table = np.array([[np.sum((labels[scored] == k) & (masks.category[scored] == c)) for c in cats]
                          for k in clusters])
        rows, cols = linear_sum_assignment(-table)
        cluster_to_category = {int(clusters[r]): int(cats[c]) for r, c in zip(rows, cols)}
    rng = np.random.default_rng(seed)
    fig, axes = plt.subplots(len(clusters), per_cluster, figsize=(per_cluster * 0.9, len(clusters) * 0.95),
                             squeeze=False)
    for row, k in enumerate(clusters):
        members = np.flatnonzero(labels == k)
        pick = rng.choice(members, min(per_cluster, len(members)), replace=False) if len(members) else []
        for col in range(per_cluster):
            ax = axes[row, col]
            ax.set_xticks([])
            ax.set_yticks([])
            for spine in ax.spines.values():
                spine.set_visible(False)
            if col >= len(pick):
                continue
            m = pick[col]
            ax.imshow(masks.thumbnails[m])
            wrong = bool(cluster_to_category) and masks.category[m] != cluster_to_category.get(int(k), -2)
            for spine in ax.spines.values():
                spine.set_visible(bool(wrong))
                spine.set_color("red")
                spine.set_linewidth(2.5)
        name = (f" = {_category_name(cluster_to_category[int(k)], category_names)}"
                if int(k) in cluster_to_category else "")
        axes[row, 0].set_ylabel(f"cluster {int(k)}{name}\n({len(members)} masks)", rotation=0, ha="right",
                                va="center", fontsize=8)
    fig.suptitle(f"Clusters of {METHOD_TITLES.get(method, method)}"
                 + (" (red frame: a mask of another true category)" if cluster_to_category else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_accuracy_bars(results: dict, path: str) -> None:
    """ACC (mean ± std over seeds) of every method, one group of bars per segmentation mode."""
    modes = list(results["modes"])
    fig, ax = plt.subplots(figsize=(10, 4.5))
    width = 0.8 / max(len(modes), 1)
    x = np.arange(len(METHODS))
    for k, mode in enumerate(modes):
        scores = results["modes"][mode]["methods"]
        means = [scores[m]["acc"]["mean"] if m in scores else 0 for m in METHODS]
        stds = [scores[m]["acc"]["std"] if m in scores else 0 for m in METHODS]
        ax.bar(x + k * width, means, width, yerr=stds, capsize=3, label=f"{mode} segmentation")
    ax.set_xticks(x + width * (len(modes) - 1) / 2)
    ax.set_xticklabels([METHOD_TITLES[m] for m in METHODS], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("ACC (%)")
    ax.set_ylim(0, 100)
    ax.legend()
    ax.set_title("Average cluster accuracy of the compared methods")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_segmentation_failures(tiles: list[np.ndarray], titles: list[str], path: str) -> None:
    """A PNG of failure tiles (services.segmenter.quality.failure_tile), one frame a row, each titled, above a
    line that says what the outline colours mean."""
    if len(tiles) != len(titles):
        raise ValueError(f"{len(tiles)} tiles but {len(titles)} titles")
    if not tiles:
        raise ValueError("no failure tile to draw")
    width = max(t.shape[1] for t in tiles)
    rows = []
    for tile, title in zip(tiles, titles):
        tile = tile.copy()
        cv2.putText(tile, title, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1)
        rows.append(np.pad(tile, ((0, 4), (0, width - tile.shape[1]), (0, 0))))
    legend = np.zeros((20, width, 3), np.uint8)
    x = 4
    for text, colour in (("left: ground truth   right: predicted masks;", (255, 255, 255)),
                         ("matched", MATCHED), ("unmatched", UNMATCHED), ("object missed", MISSED)):
        cv2.putText(legend, text, (x, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
        x += cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0] + 10
    cv2.imwrite(path, cv2.cvtColor(np.vstack(rows + [legend]), cv2.COLOR_RGB2BGR))
