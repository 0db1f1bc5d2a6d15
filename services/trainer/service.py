"""Trainer process: closed sequences and triplet batches in, projection-model versions out (wiring only).

Training itself is services.trainer.live. The trainer holds every sequence's
features (triplets name masks by sequence and offset); a batch that names a
sequence not received yet waits for it, up to ``--pending-timeout-s``, after
which its triplets over known sequences are trained and the rest counted as
dropped. After each batch: checkpoint, then publish the new version.

Persistence: received sequences are appended to a journal that is never
emptied (it is the feature store); the checkpoint holds model, optimiser and
the ids of trained batches. A restart loads both and asks the caches for
sequences and batches published meanwhile; batches already trained are
skipped. The latest version is re-published on start, since the publisher
cache of the previous process is gone.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import asdict, dataclass

from common.descriptors import split_mid_level
from common.journal import Journal, JournalRecord
from common.params import (KEEP, RESET, add_params, add_state_arguments, flags, param, params_from_args,
                           positive_int, resolve_saved_state, state_differences)
from common.runtime import (MODEL_CACHE, SEQUENCES_CACHE, TRIPLETS_CACHE, Received, Service, add_service_arguments,
                            default_state_dir, run_service)
from common.streams import SourceGaps
from common.threads import COMPUTE
from common.wire import TripletBatch, decode_sequence, decode_triplets, encode_model
from services.trainer.live import CONTINUED_EPOCHS, LiveTrainer
from services.trainer.projection import TrainingInterrupted, TrainParams

log = logging.getLogger(__name__)


@dataclass
class TrainerOptions:
    """The trainer service's own parameters (training's are TrainParams)."""

    state_dir: str = param(default_factory=lambda: default_state_dir("trainer"),
                           help="checkpoint and feature journal")
    epochs_per_batch: int = param(CONTINUED_EPOCHS, type=positive_int,
                                  help="passes over each batch that continues training (--epochs is for a fresh "
                                       "batch)")
    pending_timeout_s: float = param(60.0, help="how long a batch waits for sequences it names")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run trainer", description="Train the projection Gamma on triplet "
                                "batches and publish every new version.")
    add_service_arguments(p)
    add_params(p, TrainerOptions)
    add_state_arguments(p)
    add_params(p.add_argument_group("training"), TrainParams)
    return p


def saved_training_differences(trainer: LiveTrainer, args: argparse.Namespace):
    """The parameters saved in the loaded ``trainer``'s checkpoint that differ from the flags ``args``."""
    saved = {**asdict(trainer.params), "epochs_per_batch": trainer.epochs_per_batch}
    given = {**asdict(params_from_args(TrainParams, args)), "epochs_per_batch": args.epochs_per_batch}
    return state_differences(saved, given, {**flags(TrainParams), **flags(TrainerOptions, only=["epochs_per_batch"])})


class TrainerWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        self.service, self.args, self.keys = service, args, service.keys
        os.makedirs(args.state_dir, exist_ok=True)
        self.checkpoint_path = os.path.join(args.state_dir, "checkpoint.pt")
        self.trainer = LiveTrainer(params_from_args(TrainParams, args), args.epochs_per_batch)
        extra: dict = {}
        if os.path.exists(self.checkpoint_path) and not args.reset_state:
            extra = self.trainer.load(self.checkpoint_path)
            differences = saved_training_differences(self.trainer, args)
            if resolve_saved_state(differences, keep=args.keep_state, what=self.checkpoint_path) == KEEP:
                log.warning("--keep-state: resuming with the saved parameters, not the flags: %s",
                            "; ".join(str(d) for d in differences))
            log.info("resumed model version %d after %d batches from %s", self.trainer.version,
                     self.trainer.trained_batches, self.checkpoint_path)
        elif resolve_saved_state([], reset=args.reset_state) == RESET:
            # the sequence journal is the feature store, which no parameter changes: it is kept
            existed = os.path.exists(self.checkpoint_path)
            if existed:
                os.remove(self.checkpoint_path)
            log.warning("--reset-state: %s", f"discarded the checkpoint {self.checkpoint_path}" if existed
                        else "there was no checkpoint")
        self.batch_gaps = SourceGaps(extra.get("batch_gaps"))
        self.sequence_gaps = SourceGaps()   # rebuilt from the journal below
        self.pending: dict[str, tuple[TripletBatch, float]] = {}
        self.journal = Journal(os.path.join(args.state_dir, "sequences.journal"))
        for record in self.journal.replay():
            try:
                self._store(record.payload, record.source, record.sn, journal=False)
            except ValueError as exc:
                service.counters.reject("sequences", exc)
        service.subscribe("sequences", self.keys.sequences(), self.on_sequence, reliable=True,
                          history=SEQUENCES_CACHE)
        service.subscribe("triplets", self.keys.triplets, self.on_triplets, reliable=True, history=TRIPLETS_CACHE)
        self.models = service.publisher("model", self.keys.model, reliable=True, cache=MODEL_CACHE)
        if self.trainer.model is not None:
            self.models.put(encode_model(self.trainer.current()))
        service.every(1.0, self.expire_pending)
        self._update_info()

    def on_sequence(self, received: Received) -> None:
        if self._store(received.payload, received.source, received.sn, journal=True):
            self._train_ready()

    def _store(self, payload: bytes, source: str, sn: int, journal: bool) -> bool:
        message = decode_sequence(payload)
        if source:
            self.sequence_gaps.observe(source, sn)
        phi, _ = split_mid_level(message.features, message.extractor)    # Gamma is trained on Phi alone
        if not self.trainer.store.add(message.sequence.sequence_id, phi):
            self.service.counters.drop("sequences", "already stored")
            return False
        if journal:
            self.journal.append(JournalRecord("sequences", source, sn, payload))
        return True

    def on_triplets(self, received: Received) -> None:
        batch = decode_triplets(received.payload)
        if received.source:
            self.batch_gaps.observe(received.source, received.sn)
        if self.trainer.already_trained(batch.batch_id) or batch.batch_id in self.pending:
            self.service.counters.drop("triplets", "batch already trained")
            return
        self.pending[batch.batch_id] = (batch, time.monotonic())
        self._train_ready()

    def _train_ready(self) -> None:
        for batch_id, (batch, _) in list(self.pending.items()):
            if not self.trainer.missing(batch):
                del self.pending[batch_id]
                self._train(batch)

    def expire_pending(self) -> None:
        now = time.monotonic()
        for batch_id, (batch, since) in list(self.pending.items()):
            if now - since >= self.args.pending_timeout_s:
                del self.pending[batch_id]
                known = self.trainer.known_part(batch)
                self.service.counters.drop("triplets", "triplets naming sequences never received",
                                           len(batch) - len(known))
                if len(known):
                    self._train(known)
        self._update_info()

    def _train(self, batch: TripletBatch) -> None:
        with self.service.timed("train batch"):
            try:
                version = self.trainer.train(batch, should_stop=self.service.stopping.is_set)
            except TrainingInterrupted as exc:
                log.info("stopping: batch %s not finished (%s); it is trained again after a restart",
                         batch.batch_id, exc)
                return
        with self.service.timed("checkpoint"):
            self.trainer.save(self.checkpoint_path, {"batch_gaps": self.batch_gaps.state()})
        self.models.put(encode_model(version))
        self._update_info()

    def _update_info(self) -> None:
        self.service.info.update({"model_version": self.trainer.version, "trained_batches": self.trainer.trained_batches,
                                  "trained_triplets": self.trainer.trained_triplets, "loss": self.trainer.last_loss,
                                  "stored_sequences": len(self.trainer.store), "pending_batches": len(self.pending),
                                  "sequences_never_received": self.sequence_gaps.open_holes,
                                  "batches_never_received": self.batch_gaps.open_holes})


def main(argv: list[str] | None = None) -> int:
    return run_service("trainer", build_parser, TrainerWiring, argv, uses_torch=True, role=COMPUTE)


if __name__ == "__main__":
    sys.exit(main())
