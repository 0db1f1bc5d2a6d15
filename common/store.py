"""Growing arrays for what a live service accumulates: mask features and per-mask or per-sequence values."""
from __future__ import annotations

import numpy as np

from common.validation import check_features


class GrowableRows:
    """An array that grows along axis 0; capacity doubles, so appends cost amortised O(rows appended)."""

    def __init__(self, shape_tail: tuple[int, ...], dtype, data: np.ndarray | None = None):
        self._data = np.zeros((0, *shape_tail), dtype=dtype) if data is None else np.asarray(data, dtype=dtype)
        self.n = len(self._data)

    def append(self, rows: np.ndarray) -> None:
        need = self.n + len(rows)
        if need > len(self._data):
            bigger = np.zeros((max(need, 2 * len(self._data), 16), *self._data.shape[1:]), dtype=self._data.dtype)
            bigger[:self.n] = self._data[:self.n]
            self._data = bigger
        self._data[self.n:need] = rows
        self.n = need

    @property
    def view(self) -> np.ndarray:
        return self._data[:self.n]


class FeatureStore:
    """Mask features of every sequence, by sequence id, as one growing (n_masks, d) float32 array."""

    def __init__(self) -> None:
        self._data: GrowableRows | None = None
        self._rows: dict[str, tuple[int, int]] = {}   # sequence id -> (first row, length)

    def __contains__(self, sequence_id: str) -> bool:
        return sequence_id in self._rows

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def n(self) -> int:
        """Masks stored."""
        return 0 if self._data is None else self._data.n

    @property
    def features(self) -> np.ndarray:
        return np.zeros((0, 0), dtype=np.float32) if self._data is None else self._data.view

    def add(self, sequence_id: str, features: np.ndarray) -> bool:
        """Store a sequence's features; False if it was already stored."""
        if sequence_id in self._rows:
            return False
        features = check_features(features, f"features of sequence {sequence_id}")
        if self._data is None:
            self._data = GrowableRows((features.shape[1],), np.float32)
        elif features.shape[1] != self._data.view.shape[1]:
            raise ValueError(f"sequence {sequence_id}: features have {features.shape[1]} dimensions, "
                             f"the store has {self._data.view.shape[1]}")
        self._rows[sequence_id] = (self._data.n, len(features))
        self._data.append(features)
        return True

    def rows(self, sequence_ids: list[str], pairs: np.ndarray) -> np.ndarray:
        """Row of each (index into sequence_ids, mask offset) pair; ValueError for an offset too large."""
        table = np.array([self._rows[s] for s in sequence_ids], dtype=np.int64).reshape(-1, 2)
        start, length = table[pairs[:, 0], 0], table[pairs[:, 0], 1]
        if np.any(pairs[:, 1] >= length):
            bad = int(np.argmax(pairs[:, 1] >= length))
            raise ValueError(f"mask offset {int(pairs[bad, 1])} is beyond the {int(length[bad])} masks of "
                             f"sequence {sequence_ids[int(pairs[bad, 0])]!r}")
        return start + pairs[:, 1]
