"""2-D half of the segmenter: colour watershed that refines and merges segments.

The convexity split cuts non-convex objects (a mug and its handle, an
L-shaped toy) into several convex parts.  Here the parts become the markers
of a colour watershed (``cv2.watershed``), which also snaps their outlines to
colour edges and fills small holes in the depth.  Two parts that meet along a
watershed line are merged when they look alike (close mean CIELAB colour) and
the surface is depth-continuous across the line: a concave fold inside one
object, not an occlusion edge or two differently coloured objects touching.
Background that the parts enclose in the image (a plate's floor, cut away
with the table's plane) is left for them to flood, and the parts around one
such floor are merged: the rim of a plate or bowl is one object.  Last, a
merged part seen inside the outline of a neighbour (its convex hull in the
image) and behind it joins that neighbour: the inside of a mug or bowl behind
its near rim.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

BACKGROUND = 1  # watershed marker of pixels known to be table, wall or out of range
_OUTSIDE = -2   # padding label beyond the image border
# The two pixels either side of a line pixel: a vertical line is crossed horizontally and vice versa.
_CROSSINGS = ((0, 1), (1, 0))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """``mask`` with every region it encloses filled: ``scipy.ndimage.binary_fill_holes`` (4-connected
    background) in one ``cv2.floodFill`` of the background reachable from the border, about 10x faster."""
    padded = np.zeros((mask.shape[0] + 2, mask.shape[1] + 2), np.uint8)
    padded[1:-1, 1:-1] = mask
    cv2.floodFill(padded, None, (0, 0), 2, flags=4)
    return padded[1:-1, 1:-1] != 2


def enclosed_background(labels: np.ndarray, background: np.ndarray, min_pixels: int) -> np.ndarray:
    """Background that segments enclose in the image, as (H, W) int32 component ids >= 1 (0 elsewhere).

    The floor of a plate or a shallow bowl lies within the table's inlier band and is cut away with it,
    leaving only the rim. The segments' union is closed (5x5) first because the rim's outline is broken
    where depth is missing along its edges. Components under ``min_pixels`` are left out: the table seen
    through a mug's handle, or a sliver of it between two objects.
    """
    objects = labels > 0
    closed = cv2.morphologyEx(objects.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)) > 0
    inside = fill_holes(closed) & ~objects & background
    n, components, stats, _ = cv2.connectedComponentsWithStats(inside.astype(np.uint8), connectivity=4)
    large = stats[:, cv2.CC_STAT_AREA] >= min_pixels
    large[0] = False                                       # component 0: not enclosed
    _, renumbered = np.unique(np.where(large, np.arange(n), 0), return_inverse=True)
    return renumbered[components].astype(np.int32)


def watershed_markers(labels: np.ndarray, background: np.ndarray, invalid: np.ndarray,
                      band_px: int, max_hole_pixels: int, free: np.ndarray | None = None) -> np.ndarray:
    """Marker image for ``cv2.watershed``.

    labels: (H, W) int, segment k >= 1 or 0; background: bool, valid pixels
    cut away as plane or out of range; invalid: bool, pixels without a depth
    reading.  Segment k becomes marker k + 1 and background marker 1.  Left
    unknown (0) for the watershed to decide from colour: a ``band_px`` band
    along every boundary between two different markers, because depth edges
    are blurred and offset from colour edges on real sensors, and connected
    holes of missing depth of up to ``max_hole_pixels``; larger holes are
    taken as background so that no object floods a large unseen area.
    Pixels of ``free`` (bool, e.g. :func:`enclosed_background`) are left
    unknown too, for the segments around them to flood by colour.
    Returns (H, W) int32.
    """
    markers = np.where(labels > 0, labels + 1, 0).astype(np.int32)
    markers[background] = BACKGROUND
    if free is not None:
        markers[free] = 0
    _, holes, stats, _ = cv2.connectedComponentsWithStats(invalid.astype(np.uint8), connectivity=4)
    large = np.flatnonzero(stats[:, cv2.CC_STAT_AREA] > max_hole_pixels)
    markers[np.isin(holes, large[large > 0])] = BACKGROUND  # component 0 is "not a hole"
    if band_px > 0:
        # Unknown where two different markers are within band_px; holes (0) alone do not count.
        kernel = np.ones((2 * band_px + 1, 2 * band_px + 1), np.uint8)
        as_float = markers.astype(np.float32)  # cv2 morphology has no int32 path
        largest = cv2.dilate(as_float, kernel)
        smallest = cv2.erode(np.where(markers > 0, as_float, np.float32(np.inf)), kernel)
        markers[(markers > 0) & (largest != smallest)] = 0
    return markers


def crossings(regions: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, ...]:
    """Segment pairs on either side of every watershed-line pixel.

    regions: (H, W) int32 from ``cv2.watershed`` (-1 line, 1 background,
    >= 2 segments); depth_m: (H, W) metres, 0 = none.  Returns flat arrays
    (a, b, step, centre): the segment labels left/above and right/below the
    line pixel, the depth of the right/below pixel minus that of the left/above
    one (NaN if one has no depth) and the line pixel's flat index.
    """
    h, w = regions.shape
    padded = np.pad(regions, 1, constant_values=_OUTSIDE)
    depth = np.pad(np.where(depth_m > 0, depth_m, np.nan), 1, constant_values=np.nan)
    line = regions == -1
    parts = []
    for dy, dx in _CROSSINGS:
        before = padded[1 - dy:1 - dy + h, 1 - dx:1 - dx + w]
        after = padded[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
        hit = line & (before >= 2) & (after >= 2) & (before != after)
        step = depth[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] - depth[1 - dy:1 - dy + h, 1 - dx:1 - dx + w]
        parts.append((before[hit], after[hit], step[hit], np.flatnonzero(hit)))
    return tuple(np.concatenate(column) for column in zip(*parts))


Crossings = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def merged_crossings(cross: Crossings, component: np.ndarray) -> Crossings:
    """:func:`crossings` of the parts that merging ``component`` (region label -> part index) makes, from those
    of the regions: the same line pixels relabelled, less those between two regions of one part. Equal to
    calling :func:`crossings` on the merged image, without scanning it again."""
    a, b, step, centre = cross
    pa, pb = component[a] + 2, component[b] + 2
    apart = pa != pb
    return pa[apart], pb[apart], step[apart], centre[apart]


def nested_parts(parts: np.ndarray, depth_m: np.ndarray, min_line_px: int, min_inside: float,
                 cross: Crossings | None = None) -> np.ndarray:
    """Pairs of adjacent parts where one is seen inside the other's outline and behind it.

    parts: (H, W) int32 as from ``cv2.watershed`` (-1 line, 1 background, >= 2 parts); depth_m: (H, W)
    metres, 0 = none. A mug's or bowl's inside, seen from above, lies largely within the convex hull (in
    the image) of its outer wall and behind its near rim. An object in front of another lies inside the
    other's outline too, but in front of it; two objects side by side hardly enter each other's hull. So
    part i is nested in its neighbour o when their line has at least ``min_line_px`` crossings, at least
    ``min_inside`` of i's pixels lie in o's convex hull, and the median depth step across the line from o
    to i is positive (i is farther; crossings without depth do not count).

    ``cross``: the parts' crossings if known (:func:`merged_crossings`). Returns (P, 2) int64 (outer, inner)
    part labels.
    """
    a, b, step, _ = crossings(parts, depth_m) if cross is None else cross
    low, high = np.minimum(a, b), np.maximum(a, b)
    n = int(parts.max()) + 1
    pair, inverse, length = np.unique(low.astype(np.int64) * n + high, return_inverse=True, return_counts=True)
    boxes = ndimage.find_objects(np.clip(parts, 0, None))
    found = []
    for k in np.flatnonzero(length >= min_line_px):
        p, q = divmod(int(pair[k]), n)
        on = inverse == k
        from_p = np.where(a[on] == p, step[on], -step[on])      # depth of q's side minus p's
        from_p = from_p[~np.isnan(from_p)]
        if len(from_p) == 0 or np.median(from_p) == 0:
            continue
        outer, inner = (p, q) if np.median(from_p) > 0 else (q, p)
        box = tuple(slice(min(u.start, v.start), max(u.stop, v.stop)) for u, v in zip(boxes[outer - 1], boxes[inner - 1]))
        window = parts[box]
        ys, xs = np.nonzero(window == outer)
        hull = np.zeros(window.shape, np.uint8)
        cv2.fillConvexPoly(hull, cv2.convexHull(np.column_stack([xs, ys]).astype(np.int32)), 1)
        is_inner = window == inner
        if np.count_nonzero(hull.astype(bool) & is_inner) >= min_inside * np.count_nonzero(is_inner):
            found.append((outer, inner))
    return np.array(found, dtype=np.int64).reshape(-1, 2)


def small_parts(parts: np.ndarray, depth_m: np.ndarray, max_pixels: int, min_line_px: int,
                max_depth_step_m: float, cross: Crossings | None = None) -> np.ndarray:
    """(P, 2) int64 (small part, neighbour) pairs: each part under ``max_pixels`` pixels with the neighbour it
    shares the most depth-continuous line crossings with (at least ``min_line_px``, and at least half of
    their line continuous); parts without such a neighbour are left out. ``cross`` as in :func:`nested_parts`."""
    a, b, step, _ = crossings(parts, depth_m) if cross is None else cross
    n = int(parts.max()) + 1
    size = np.bincount(np.clip(parts, 0, None).ravel(), minlength=n)
    low, high = np.minimum(a, b), np.maximum(a, b)
    pair, inverse = np.unique(low.astype(np.int64) * n + high, return_inverse=True)
    length = np.bincount(inverse, minlength=len(pair))
    continuous = np.bincount(inverse, weights=(np.abs(step) <= max_depth_step_m) * 1.0, minlength=len(pair))
    ok = (continuous >= min_line_px) & (continuous >= 0.5 * length)
    pa, pb = np.divmod(pair[ok], n)
    score = continuous[ok]
    small = np.r_[pa, pb], np.r_[pb, pa], np.r_[score, score]
    keep = size[small[0]] < max_pixels
    part, neighbour, score = small[0][keep], small[1][keep], small[2][keep]
    order = np.lexsort((neighbour, -score, part))       # per part, the best neighbour first
    part, neighbour = part[order], neighbour[order]
    first = np.r_[True, part[1:] != part[:-1]] if len(part) else np.zeros(0, bool)
    return np.column_stack([part[first], neighbour[first]]).astype(np.int64).reshape(-1, 2)


def floor_front_step(regions: np.ndarray, enclosed: np.ndarray, depth_m: np.ndarray, floor_region: np.ndarray,
                     n: int) -> np.ndarray:
    """Per (enclosed floor, region) key of ``floor_region`` (floor * n + region): the median, over the floor
    pixels the region flooded next to its own pixels, of the nearest own depth in the 3x3 window minus the
    floor pixel's depth (negative: the region stands in front of the floor there); NaN where none has depth.
    A plate's rim sits a centimetre or two above its floor; an object in front of the plate, decimetres."""
    h, w = regions.shape
    own = (regions >= 2) & (enclosed == 0) & (depth_m > 0)
    floor_px = (enclosed > 0) & (regions >= 2) & (depth_m > 0)
    ys, xs = np.nonzero(floor_px)
    nearest = np.full(len(ys), np.inf, np.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ny, nx = np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)
            same = own[ny, nx] & (regions[ny, nx] == regions[ys, xs])
            nearest = np.where(same, np.minimum(nearest, depth_m[ny, nx]), nearest)
    edge = np.isfinite(nearest)
    key = enclosed[ys, xs][edge].astype(np.int64) * n + regions[ys, xs][edge]
    step = nearest[edge] - depth_m[ys, xs][edge]
    out = np.full(len(floor_region), np.nan)
    order = np.argsort(key, kind="stable")
    key, step = key[order], step[order]
    starts = np.searchsorted(key, floor_region, "left")
    stops = np.searchsorted(key, floor_region, "right")
    for i, (a, b) in enumerate(zip(starts, stops)):
        if b > a:
            out[i] = np.median(step[a:b])
    return out


def merge_similar(regions: np.ndarray, color_rgb: np.ndarray, depth_m: np.ndarray,
                  color_distance: float, lightness_weight: float, max_depth_step_m: float,
                  min_boundary_px: int, enclosed: np.ndarray | None = None, rim_ratio: float = 0.0,
                  rim_continuity: float = 0.9, nested_fraction: float = 0.0,
                  small_part_pixels: int = 0, enclosing_max_front_m: float = 0.0,
                  small_part_min_line_px: int = 3) -> np.ndarray:
    """Merge watershed regions that are one object cut by the convexity test.

    Regions a, b merge when their shared watershed line has at least
    ``min_boundary_px`` pixels, their mean CIELAB colours differ by at most
    ``color_distance`` (lightness difference scaled by ``lightness_weight``
    because shading changes lightness between faces of one object), and at
    least half of the crossings of the line step by at most
    ``max_depth_step_m`` in depth (crossings without depth do not object).
    Regions that each flooded at least ``min_boundary_px`` pixels of one
    component of ``enclosed`` (:func:`enclosed_background`) merge too,
    whatever their colours: the pieces of a plate's rim around its floor.
    With ``rim_ratio`` > 0, regions also merge whatever their colours when their
    line is at least ``rim_ratio`` times the square root of the smaller region's
    area and at least ``rim_continuity`` of its crossings are depth-continuous:
    a mug seen from above, cut along its rim into its inside and its outer wall
    (concave against each other, of different shading); two objects side by side
    share a short line, and one in front of another a depth step.
    With ``nested_fraction`` > 0, the parts merged so far then join a neighbour
    they are nested in (:func:`nested_parts` with that ``min_inside``): a mug's
    inside behind its near rim, whose line shows a depth step.
    With ``enclosing_max_front_m`` > 0, a region does not join an enclosed floor
    it stands more than that in front of (:func:`floor_front_step`): a box before
    a plate floods a little of the plate's floor too.
    With ``small_part_pixels`` > 0, each merged part still smaller than that
    finally joins its neighbour by :func:`small_parts` with at least
    ``small_part_min_line_px`` continuous crossings (a thin object's tip cut off
    by the convexity test, of another colour, would be dropped as noise).
    Line pixels between merged regions join them, and line pixels with a
    single segment around join that segment.

    Returns (H, W) int32: 0 background / line, merged segments 1..K.
    """
    n = int(regions.max()) + 1
    flat = np.clip(regions, 0, None).ravel()
    lab = cv2.cvtColor(color_rgb.astype(np.float32) / 255.0, cv2.COLOR_RGB2LAB).reshape(-1, 3)
    size = np.maximum(np.bincount(flat, minlength=n), 1)
    mean = np.stack([np.bincount(flat, weights=lab[:, c], minlength=n) / size for c in range(3)], axis=1)

    a, b, step, centre = crossings(regions, depth_m)
    low, high = np.minimum(a, b), np.maximum(a, b)
    pair, inverse = np.unique(low.astype(np.int64) * n + high, return_inverse=True)
    length = np.bincount(inverse, minlength=len(pair))
    continuous = np.bincount(inverse, weights=~(np.abs(step) > max_depth_step_m) * 1.0, minlength=len(pair))
    pa, pb = np.divmod(pair, n)
    diff = (mean[pa] - mean[pb]) * [lightness_weight, 1.0, 1.0]
    merge = ((length >= min_boundary_px) & (np.linalg.norm(diff, axis=1) <= color_distance)
             & (continuous >= 0.5 * length))
    if rim_ratio > 0:
        long_line = length >= np.maximum(min_boundary_px, rim_ratio * np.sqrt(np.minimum(size[pa], size[pb])))
        merge |= (pa >= 2) & long_line & (continuous >= rim_continuity * length)

    pa, pb = pa[merge], pb[merge]
    if enclosed is not None and enclosed.max() > 0:
        # Each region that flooded enough of an enclosed component is linked to the first (lowest-numbered)
        # region that flooded it.
        inside = (enclosed > 0) & (regions >= 2)
        floor_region, flooded = np.unique(enclosed[inside].astype(np.int64) * n + regions[inside],
                                          return_counts=True)
        linked = flooded >= min_boundary_px
        if enclosing_max_front_m > 0:
            # NaN (no depth where they meet) does not object, as crossings without depth do not
            linked &= ~(floor_front_step(regions, enclosed, depth_m, floor_region, n) < -enclosing_max_front_m)
        floor, region = np.divmod(floor_region[linked], n)
        first = np.r_[True, floor[1:] != floor[:-1]][:len(floor)]
        pa, pb = np.r_[pa, region[first][np.cumsum(first) - 1]], np.r_[pb, region]
    graph = coo_matrix((np.ones(len(pa)), (pa, pb)), shape=(n, n))
    _, component = connected_components(graph, directed=False)
    if nested_fraction > 0:
        # The same test on the parts merged so far, each a component labelled 2.. in the watershed's convention.
        parts = np.where(regions >= 2, component[flat].reshape(regions.shape) + 2, regions).astype(np.int32)
        nested = nested_parts(parts, depth_m, min_boundary_px, nested_fraction,
                              merged_crossings((a, b, step, centre), component)) - 2
        if len(nested):
            graph = coo_matrix((np.ones(len(nested)), (nested[:, 0], nested[:, 1])), shape=(n, n))
            _, joined = connected_components(graph, directed=False)
            component = joined[component]
    if small_part_pixels > 0:
        parts = np.where(regions >= 2, component[flat].reshape(regions.shape) + 2, regions).astype(np.int32)
        small = small_parts(parts, depth_m, small_part_pixels, small_part_min_line_px, max_depth_step_m,
                            merged_crossings((a, b, step, centre), component)) - 2
        if len(small):
            graph = coo_matrix((np.ones(len(small)), (small[:, 0], small[:, 1])), shape=(n, n))
            _, joined = connected_components(graph, directed=False)
            component = joined[component]
    # Renumber components of segment labels (>= 2) as 1..K in label order; the rest is 0.
    is_segment = np.arange(n) >= 2
    _, first = np.unique(component[is_segment], return_inverse=True)
    mapping = np.zeros(n, dtype=np.int32)
    mapping[is_segment] = first + 1
    merged = mapping[flat].reshape(regions.shape)
    joined = mapping[a] == mapping[b]
    merged.ravel()[centre[joined]] = mapping[a][joined]
    return _claim_outlines(merged, regions == -1)


def _claim_outlines(merged: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Give line pixels that touch exactly one segment (its outline against the background) to it.

    The watershed line runs on the colour edge itself, which belongs to the
    object as much as to the background; leaving it out would shave a pixel
    off every mask.  Modifies and returns ``merged``.
    """
    kernel = np.ones((3, 3), np.uint8)
    as_float = merged.astype(np.float32)
    largest = cv2.dilate(as_float, kernel)
    smallest = cv2.erode(np.where(merged > 0, as_float, np.float32(np.inf)), kernel)
    outline = line & (merged == 0) & (largest == smallest)
    merged[outline] = largest[outline]
    return merged
