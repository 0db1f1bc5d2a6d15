"""Featurizer process: the masks of a frame in, their generic features Phi out, with the mid-level and
depth-shape columns after them (wiring only).

Crops and features are the offline path's own (``featurize``: ``crop_segment``
then the extractor), so live and offline features agree. Input segments and
output feature batches are reliable streams; see common.runtime.
"""
from __future__ import annotations

import argparse
import sys
import time

from common.params import add_params, params_from_args
from common.threads import COMPUTE
from common.runtime import FEATURES_CACHE, SEGMENTS_CACHE, Received, Service, add_service_arguments, run_service
from common.wire import FeatureBatch, append_trace, decode_segments, encode_features
from services.featurizer.featurize import FeaturizerParams, extractor_from_params, frame_features


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run featurizer", description="Crop each mask and extract its features.")
    add_service_arguments(p)
    add_params(p, FeaturizerParams)
    return p


class FeaturizerWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        params = params_from_args(FeaturizerParams, args)
        self.service, self.crop_context = service, params.crop_context
        self.extractor = extractor_from_params(params)
        service.info["extractor"] = self.extractor.name
        if hasattr(self.extractor, "backend"):      # a CNN: say what --backend and --precision auto chose
            service.info["backend"] = self.extractor.backend
            service.info["precision"] = self.extractor.precision
        service.subscribe("segments", service.keys.segments(), self.on_segments, reliable=True,
                          history=SEGMENTS_CACHE)

    def on_segments(self, received: Received) -> None:
        message = decode_segments(received.payload)
        features = frame_features(message.color, message.segments, self.extractor, message.shape, self.crop_context)
        batch = FeatureBatch(message.camera_id, message.video_id, message.index, message.timestamp_ns,
                             self.extractor.name, message.segments, features)
        publisher = self.service.publisher("features", self.service.keys.features(message.camera_id),
                                           reliable=True, cache=FEATURES_CACHE)
        publisher.put(encode_features(batch), append_trace(received.attachment, "featurizer", received.received_ns,
                                                           received.started_ns, time.time_ns()))


def main(argv: list[str] | None = None) -> int:
    return run_service("featurizer", build_parser, FeaturizerWiring, argv, uses_torch=True, role=COMPUTE)


if __name__ == "__main__":
    sys.exit(main())
