"""Builders the tests and the benchmarks share: rendered segmenter scenes, data-set folders in published layouts, a live pipeline of real processes."""
