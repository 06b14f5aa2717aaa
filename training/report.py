"""Metrics table and plots of evaluation runs (pure formatting; no simulation here)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.metrics import METRIC_KEYS

_HEADERS = {
    "avg_speed_mps": "avg speed m/s",
    "avg_fuel_ml_s": "avg fuel ml/s",
    "collisions": "collisions",
    "throughput_veh_h": "throughput veh/h",
    "mean_delay_s": "mean delay s",
}


def mean_record(records: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, float]:
    """Mean of each numeric key over the episode records."""
    return {key: float(np.mean([r[key] for r in records])) for key in keys}


def format_table(
    records: Sequence[dict[str, Any]], extra_keys: Sequence[str] = (), title: str = ""
) -> str:
    """Plain-text table: one row per episode (by seed) and a final ``mean`` row."""
    keys = list(METRIC_KEYS) + list(extra_keys)
    headers = ["seed"] + [_HEADERS.get(k, k) for k in keys]
    rows = [[str(r["seed"])] + [_fmt(r[k]) for k in keys] for r in records]
    if records:
        mean = mean_record(records, keys)
        rows.append(["mean"] + [_fmt(mean[k]) for k in keys])
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(headers)]
    lines = [title] if title else []
    lines.append("  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True)))
    lines.append("  ".join("-" * w for w in widths))
    for index, row in enumerate(rows):
        if records and index == len(rows) - 1:
            lines.append("  ".join("-" * w for w in widths))
        lines.append("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    if isinstance(value, int):
        return str(value)
    return f"{value:.2f}"


def plot_series(
    runs: dict[str, Sequence[dict[str, Any]]], step_length_s: float, path: Path
) -> Path:
    """PNG of mean speed and mean fuel over an episode's time, averaged over each run's
    episodes (steps with an empty road are gaps), one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_speed, ax_fuel) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for label, records in runs.items():
        speed = _nanmean_rows([r["speed_series"] for r in records])
        fuel = _nanmean_rows([r["fuel_series"] for r in records])
        t = np.arange(1, len(speed) + 1) * step_length_s
        ax_speed.plot(t, speed, label=label)
        ax_fuel.plot(t, fuel, label=label)
    ax_speed.set_ylabel("mean speed (m/s)")
    ax_fuel.set_ylabel("mean fuel (ml/s)")
    ax_fuel.set_xlabel("time in episode (s)")
    ax_speed.legend()
    ax_speed.grid(alpha=0.3)
    ax_fuel.grid(alpha=0.3)
    fig.suptitle("All vehicles on the road, mean over episodes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _nanmean_rows(rows: Sequence[Sequence[float | None]]) -> np.ndarray:
    array = np.array(
        [[math.nan if v is None else v for v in row] for row in rows], dtype=float
    )
    with np.errstate(all="ignore"):
        counts = (~np.isnan(array)).sum(axis=0)
        sums = np.nansum(array, axis=0)
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
