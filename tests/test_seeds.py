"""Seeds: the training, selection and report streams are disjoint by construction, and every
tool that evaluates refuses seeds that would spoil the separation."""

from __future__ import annotations

import itertools

import pytest

from cav_core.seeds import (
    DEVELOPMENT,
    MAX_SEED,
    REPORT,
    REPORT_FIRST,
    SELECTION,
    SELECTION_FIRST,
    STREAMS,
    TRAINING,
    SeedError,
    check_evaluation_seeds,
    seed_range,
    stream_of,
    training_seed,
)

FULL_BUDGET_EPISODES = 1_500_000 // 200


def test_the_streams_are_disjoint_and_fit_sumo() -> None:
    ordered = sorted(STREAMS, key=lambda s: s.first)
    for low, high in itertools.pairwise(ordered):
        assert low.last < high.first, (low, high)
    assert ordered[-1].last <= MAX_SEED
    assert SELECTION.first == SELECTION_FIRST and REPORT.first == REPORT_FIRST


@pytest.mark.parametrize("run_seed", [0, 1, 2, 10, 20, 99])
def test_a_full_budget_run_trains_only_on_the_training_stream(run_seed: int) -> None:
    """The old scheme (``seed * 100_000 + k``) put seed 0's episodes on 0-7,499 and seed 10's on
    the selection seeds; every run seed now stays in the training stream."""
    seeds = [training_seed(run_seed, k) for k in range(FULL_BUDGET_EPISODES)]
    assert all(TRAINING.contains(s) for s in seeds)
    assert not any(SELECTION.meets(s) or REPORT.meets(s) or DEVELOPMENT.meets(s) for s in seeds)
    assert len(set(seeds)) > 0.99 * len(seeds)  # a hash, not a constant


def test_training_seeds_are_deterministic_and_differ_across_runs() -> None:
    assert training_seed(3, 17) == training_seed(3, 17)
    assert training_seed(3, 17) != training_seed(4, 17)
    assert training_seed(3, 17) != training_seed(3, 18)
    with pytest.raises(SeedError):
        training_seed(-1, 0)


def test_evaluations_that_meet_the_training_stream_are_refused() -> None:
    with pytest.raises(SeedError, match="training"):
        check_evaluation_seeds(TRAINING.first + 5, 10)
    with pytest.raises(SeedError, match="training"):
        check_evaluation_seeds(TRAINING.first - 5, 10)  # a block that runs into it
    with pytest.raises(SeedError, match="SUMO"):
        check_evaluation_seeds(MAX_SEED, 2)
    assert check_evaluation_seeds(REPORT_FIRST, 100) == "report"
    assert check_evaluation_seeds(5000, 100) == "development"
    assert check_evaluation_seeds(SELECTION_FIRST, 10) == "selection"


def test_a_report_needs_held_out_seeds() -> None:
    assert check_evaluation_seeds(REPORT_FIRST, 100, report=True) == "report"
    for first in (5000, SELECTION_FIRST, REPORT.last):  # development, selection, past the end
        with pytest.raises(SeedError, match="held-out"):
            check_evaluation_seeds(first, 100, report=True, flag="--seed")


def test_stream_names_and_ranges() -> None:
    assert stream_of(SELECTION.last, 2) == "selection+report"
    assert stream_of(MAX_SEED) == "none"
    assert seed_range(2_000_000, 100) == "2000000-2000099"
