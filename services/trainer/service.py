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

from common.journal import Journal, JournalRecord
from common.runtime import (MODEL_CACHE, SEQUENCES_CACHE, TRIPLETS_CACHE, Received, Service, add_service_arguments,
                            default_state_dir)
from common.streams import SourceGaps
from common.wire import TripletBatch, decode_sequence, decode_triplets, encode_model
from services.trainer.live import CONTINUED_EPOCHS, LiveTrainer
from services.trainer.projection import TrainParams

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run trainer", description="Train the projection Gamma on triplet "
                                "batches and publish every new version.")
    add_service_arguments(p)
    t = TrainParams()
    p.add_argument("--state-dir", default=default_state_dir("trainer"), help="checkpoint and feature journal")
    p.add_argument("--epochs", type=int, default=t.epochs,
                   help=f"passes over a fresh batch, the one on the settled graph (default {t.epochs}, rws eval's)")
    p.add_argument("--epochs-per-batch", type=int, default=CONTINUED_EPOCHS,
                   help=f"passes over each batch that continues training (default {CONTINUED_EPOCHS})")
    p.add_argument("--alpha", type=float, default=t.alpha, help=f"triplet margin (default {t.alpha})")
    p.add_argument("--lr", type=float, default=t.lr, help=f"SGD learning rate (default {t.lr})")
    p.add_argument("--loss", choices=["soft", "standard"], default=t.loss, help="soft (the paper's) or standard")
    p.add_argument("--pending-timeout-s", type=float, default=60.0,
                   help="how long a batch waits for sequences it names (default 60)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation and batch order")
    return p


class TrainerWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        self.service, self.args, self.keys = service, args, service.keys
        os.makedirs(args.state_dir, exist_ok=True)
        self.checkpoint_path = os.path.join(args.state_dir, "checkpoint.pt")
        self.trainer = LiveTrainer(TrainParams(loss=args.loss, alpha=args.alpha, lr=args.lr,
                                               epochs=args.epochs, seed=args.seed), args.epochs_per_batch)
        extra: dict = {}
        if os.path.exists(self.checkpoint_path):
            extra = self.trainer.load(self.checkpoint_path)
            log.info("resumed model version %d after %d batches from %s", self.trainer.version,
                     self.trainer.trained_batches, self.checkpoint_path)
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
        if not self.trainer.store.add(message.sequence.sequence_id, message.features):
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
            version = self.trainer.train(batch)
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
    args = build_parser().parse_args(argv)
    service = Service("trainer", args)
    TrainerWiring(service, args)
    service.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
