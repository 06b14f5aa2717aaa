"""``cav-bench train`` prints, in one run, the learner against the ``GRUCell`` loop, the measured
run, ``train_ratio`` against raw libsumo timed on the run's own scenario, and the projection.
Speed is never asserted; that every figure is there, positive and consistent, is."""

from __future__ import annotations

import re

import pytest

pytestmark = [pytest.mark.sumo]


def test_the_train_benchmark_prints_train_ratio_against_raw_libsumo_on_its_scenario(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    import bench.train as bench_train

    scenarios: list[int] = []
    measure = bench_train.raw_libsumo_rate

    def spy(config, episodes=3, seed=0):  # type: ignore[no-untyped-def]
        scenarios.append(config.episode_steps)
        return measure(config, episodes, seed)

    monkeypatch.setattr(bench_train, "raw_libsumo_rate", spy)
    projected = bench_train.main_train(
        steps=400, budget=1000, workers=1, device="cpu",
        extra=("--batch-size", "2", "--eval-every", "0", "--eval-episodes", "1",
               "--set", "episode_steps=40"))
    out = capsys.readouterr().out
    assert scenarios == [40, 40]  # before and after the run, on the run's own scenario
    speedup = re.search(r"GRUCell loop [0-9.]+ updates/s \(x([0-9.]+)\)", out)
    assert speedup and float(speedup.group(1)) > 0
    ratio = re.search(r"train_ratio=([0-9.]+)", out)
    late = re.search(r"([0-9,]+) steps/s over its second half", out)
    raw = re.search(r"before and after the run\): ([0-9,]+) steps/s", out)
    assert ratio and late and raw
    # The printed figures are rounded (rates to 1 step/s, the ratio to 3 decimals).
    assert float(ratio.group(1)) == pytest.approx(
        float(late.group(1).replace(",", "")) / float(raw.group(1).replace(",", "")), abs=1e-3)
    assert out.strip().splitlines()[-1] == f"projected_minutes={projected:.1f}"
