"""Episode seeds: disjoint streams for training, checkpoint selection and reporting.

An episode's traffic (SUMO's random streams, the arrivals) is a function of its seed alone, so a
figure is only held out if no training episode and no checkpoint choice ever ran its seeds. The
streams below are disjoint ranges of SUMO's ``--seed`` (a 32-bit signed int), fixed here and
nowhere else:

=================  =============================  ============================================
stream             seeds                          used by
=================  =============================  ============================================
``development``    0 - 999,999                    tests, tuning, debugging, ad-hoc runs
``selection``      1,000,000 - 1,999,999          the trainer's greedy evaluations, which pick
                                                  the ``best`` checkpoint
``report``         2,000,000 - 2,999,999          every reported figure: the README, the
                                                  comparison and method tables, the demo
``training``       1,000,000,000 - 1,999,999,999  training episodes (:func:`training_seed`)
=================  =============================  ============================================

A training episode's seed is a hash of ``(run seed, episode index)`` into the training stream
(:func:`training_seed`), so no run seed and no budget can reach an evaluation range: this is what
the old ``run_seed * 100_000 + k`` scheme got wrong (a full run of seed 0 trained on 0-7,499,
seed 10 on the selection seeds). :func:`check_evaluation_seeds` refuses an evaluation whose seeds
meet the training stream (or, for a report, anything outside the report stream), and
:func:`stream_of` names the stream of a range, so every tool can say what its seeds are.

Pure Python: no ROS, SUMO or torch.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass


@dataclass(frozen=True)
class SeedStream:
    """A named, half-open range of episode seeds ``[first, first + size)``."""

    name: str
    first: int
    size: int

    @property
    def last(self) -> int:
        """The last seed of the stream (inclusive)."""
        return self.first + self.size - 1

    def contains(self, first: int, count: int = 1) -> bool:
        """Whether every seed of ``[first, first + count)`` lies in this stream."""
        return self.first <= first and first + count - 1 <= self.last

    def meets(self, first: int, count: int = 1) -> bool:
        """Whether any seed of ``[first, first + count)`` lies in this stream."""
        return first <= self.last and first + count - 1 >= self.first

    def describe(self) -> str:
        return f"{self.name} seeds {self.first:,}-{self.last:,}"


DEVELOPMENT = SeedStream("development", 0, 1_000_000)
"""Tests, tuning and ad-hoc runs: never held out (anything may have been tuned on them)."""
SELECTION = SeedStream("selection", 1_000_000, 1_000_000)
"""The trainer's greedy evaluations: the ``best`` checkpoint is chosen on them."""
REPORT = SeedStream("report", 2_000_000, 1_000_000)
"""Held out: every reported figure. No training episode and no checkpoint choice uses them."""
TRAINING = SeedStream("training", 1_000_000_000, 1_000_000_000)
"""Training episodes, drawn by :func:`training_seed`."""
STREAMS: tuple[SeedStream, ...] = (DEVELOPMENT, SELECTION, REPORT, TRAINING)
MAX_SEED = 2**31 - 1
"""SUMO's ``--seed`` is a signed 32-bit int."""

SELECTION_FIRST = SELECTION.first
"""The first seed of every run's in-training evaluations (the same block each time, so a run's
evaluations compare with each other and across runs)."""
CONFIRM_FIRST = SELECTION.first + 500_000
"""The first seed of a run's end-of-run confirmation (:mod:`training.selection`, rule 3): a
block of the selection stream that no in-training evaluation runs, so a ``best`` chosen on the
evaluations' seeds is checked on episodes its choice never saw."""
REPORT_FIRST = REPORT.first
"""The first held-out seed: the default of every reporting command."""


class SeedError(ValueError):
    """Seeds that would break the separation of the streams."""


def _check_disjoint(streams: tuple[SeedStream, ...]) -> None:
    ordered = sorted(streams, key=lambda s: s.first)
    for low, high in itertools.pairwise(ordered):
        if low.last >= high.first:
            raise AssertionError(f"{low.describe()} overlaps {high.describe()}")
    if ordered[-1].last > MAX_SEED:
        raise AssertionError(f"{ordered[-1].describe()} exceeds SUMO's seed range")


_check_disjoint(STREAMS)


def training_seed(run_seed: int, episode: int) -> int:
    """The seed of training episode ``episode`` (0-based, in the order a run issues them) of the
    run seeded ``run_seed``: a hash of both into the training stream. Deterministic across
    processes and machines (BLAKE2b, not Python's salted ``hash``)."""
    if run_seed < 0 or episode < 0:
        raise SeedError(f"run seed {run_seed} and episode {episode} must be >= 0")
    digest = hashlib.blake2b(f"{run_seed}:{episode}".encode(), digest_size=8).digest()
    return TRAINING.first + int.from_bytes(digest, "big") % TRAINING.size


def stream_of(first: int, count: int = 1) -> str:
    """The name of the stream holding every seed of ``[first, first + count)``, or a
    description of the streams it crosses (``"development+selection"``), or ``"none"``."""
    for stream in STREAMS:
        if stream.contains(first, count):
            return stream.name
    met = [s.name for s in STREAMS if s.meets(first, count)]
    return "+".join(met) if met else "none"


def check_evaluation_seeds(first: int, count: int, *, report: bool = False,
                           flag: str = "--seed") -> str:
    """Refuse evaluation seeds ``[first, first + count)`` that meet the training stream (or run
    past SUMO's seed range); with ``report``, refuse anything outside the report stream. Returns
    the range's stream name (for the tool to print). ``flag`` names the option in the error."""
    if first < 0 or count < 1:
        raise SeedError(f"{flag} {first} must be >= 0 and the episode count {count} >= 1")
    if first + count - 1 > MAX_SEED:
        raise SeedError(f"{flag} {first} + {count} episodes runs past SUMO's seed range "
                        f"({MAX_SEED:,})")
    if TRAINING.meets(first, count):
        raise SeedError(f"{flag} {first}: seeds {first:,}-{first + count - 1:,} meet the "
                        f"{TRAINING.describe()}; evaluate on {REPORT.describe()} (held out)")
    if report and not REPORT.contains(first, count):
        raise SeedError(f"{flag} {first}: a reported figure needs held-out seeds, but "
                        f"{first:,}-{first + count - 1:,} are {stream_of(first, count)} seeds; "
                        f"use {REPORT.describe()}")
    return stream_of(first, count)


def seed_range(first: int, count: int) -> str:
    """``first-last``: how ``metrics.csv`` and the reports write a block of seeds."""
    return f"{first}-{first + count - 1}"
