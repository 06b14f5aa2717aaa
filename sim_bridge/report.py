"""Metrics table and plots of evaluation runs (pure formatting; no simulation here), and the
check every command line runs on its output paths before it starts (:func:`check_writable`)."""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.metrics import METRIC_KEYS
from sim_bridge.stats import ci95

_HEADERS = {
    "avg_speed_mps": "avg speed m/s",
    "avg_fuel_ml_s": "avg fuel ml/s",
    "collisions": "collisions",
    "throughput_veh_h": "throughput veh/h",
    "mean_delay_s": "mean delay s",
}


PSEUDO_FILESYSTEMS = frozenset({
    "proc", "sysfs", "cgroup", "cgroup2", "debugfs", "tracefs", "securityfs", "configfs",
    "pstore", "bpf", "efivarfs", "fusectl", "binfmt_misc", "autofs", "mqueue", "devpts", "nsfs",
    "selinuxfs", "rpc_pipefs",
})
"""Kernel filesystems whose files are not places for results (``os.access`` may still say
*writable* there, to root)."""


def _filesystem_of(path: Path) -> str | None:
    """The type of the filesystem ``path`` (existing) lies on, from ``/proc/self/mountinfo``
    (``None`` where that cannot be read)."""
    try:
        lines = Path("/proc/self/mountinfo").read_text().splitlines()
    except OSError:
        return None
    target = os.path.realpath(path)
    best, fstype = "", None
    for line in lines:
        fields = line.split()
        if "-" not in fields or len(fields) < 5:
            continue
        mount = fields[4].replace("\\040", " ")
        inside = target == mount or target.startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best):  # the innermost mount wins (later ones too)
            best, fstype = mount, fields[fields.index("-") + 1]
    return fstype


def check_writable(path: Path, flag: str, folder: bool = False) -> None:
    """Raise ``ValueError`` naming ``flag`` unless ``path`` (a file, or a folder with ``folder``)
    can be created or written: it is not of the other kind, it is not on a kernel filesystem
    (``/proc``, ``/sys``: :data:`PSEUDO_FILESYSTEMS`), and its nearest existing ancestor is a
    folder in which a file can actually be created (tried: a temporary file is created there and
    removed at once, since ``os.access`` can say *writable* where nothing can be created). An
    existing file must be writable. Leaves nothing behind."""
    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        raise ValueError(f"{flag} {path} is {'a file' if folder else 'a folder'}")
    ancestor = path if path.exists() else path.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    fstype = _filesystem_of(ancestor)
    if fstype in PSEUDO_FILESYSTEMS:
        raise ValueError(f"{flag} {path} is not writable: {ancestor} is on the kernel's {fstype} "
                         "filesystem, not a place for files")
    if path.exists() and not folder:
        if not os.access(path, os.W_OK):
            raise ValueError(f"{flag} {path} is not writable")
        return
    folder_to_try = path if path.exists() else ancestor
    if not folder_to_try.is_dir():
        raise ValueError(f"{flag} {path} is not writable: {folder_to_try} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=folder_to_try, prefix=".cav-write-check-")
    except OSError as exc:
        raise ValueError(f"{flag} {path} is not writable: cannot create a file in "
                         f"{folder_to_try} ({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)


def mean_record(records: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, float]:
    """Mean of each numeric key over the episode records."""
    return {key: float(np.mean([r[key] for r in records])) for key in keys}


def ci95_record(records: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, float]:
    """Half-width of the 95 % confidence interval of each key's mean over the records."""
    return {key: ci95([float(r[key]) for r in records]) for key in keys}


def format_table(
    records: Sequence[dict[str, Any]], extra_keys: Sequence[str] = (), title: str = ""
) -> str:
    """Plain-text table: one row per episode (by seed), then ``mean`` and ``ci95`` (half-width
    of the 95 % confidence interval of the mean) rows."""
    keys = list(METRIC_KEYS) + list(extra_keys)
    headers = ["seed"] + [_HEADERS.get(k, k) for k in keys]
    rows = [[str(r["seed"])] + [_fmt(r[k]) for k in keys] for r in records]
    summary_rows = 0
    if records:
        mean = mean_record(records, keys)
        half = ci95_record(records, keys)
        rows.append(["mean"] + [_fmt(mean[k]) for k in keys])
        rows.append(["ci95"] + [f"{half[k]:.2f}" for k in keys])
        summary_rows = 2
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(headers)]
    lines = [title] if title else []
    lines.append("  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True)))
    lines.append("  ".join("-" * w for w in widths))
    for index, row in enumerate(rows):
        if summary_rows and index == len(rows) - summary_rows:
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
        speed = nanmean_rows([r["speed_series"] for r in records])
        fuel = nanmean_rows([r["fuel_series"] for r in records])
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


def nanmean_rows(rows: Sequence[Sequence[float | None]]) -> np.ndarray:
    array = np.array(
        [[math.nan if v is None else v for v in row] for row in rows], dtype=float
    )
    with np.errstate(all="ignore"):
        counts = (~np.isnan(array)).sum(axis=0)
        sums = np.nansum(array, axis=0)
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def plot_run(
    records: Sequence[dict[str, Any]],
    snapshot: Sequence[dict[str, Any]],
    net_path: Path,
    path: Path,
    title: str,
    step_length_s: float = 0.1,
    snapshot_time_s: float | None = None,
) -> Path:
    """PNG with mean speed and fuel over the episode (mean over episodes) and a top-down
    snapshot of the junction: lanes from the SUMO network, vehicles coloured by speed, CAVs
    outlined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import sumolib
    from matplotlib.patches import Polygon

    fig = plt.figure(figsize=(12, 6))
    grid = fig.add_gridspec(2, 2, width_ratios=(1.3, 1.0))
    ax_speed = fig.add_subplot(grid[0, 0])
    ax_fuel = fig.add_subplot(grid[1, 0], sharex=ax_speed)
    ax_map = fig.add_subplot(grid[:, 1])
    speed = nanmean_rows([r["speed_series"] for r in records])
    fuel = nanmean_rows([r["fuel_series"] for r in records])
    t = np.arange(1, len(speed) + 1) * step_length_s
    ax_speed.plot(t, speed)
    ax_fuel.plot(t, fuel, color="tab:orange")
    ax_speed.set_ylabel("mean speed (m/s)")
    ax_fuel.set_ylabel("mean fuel (ml/s)")
    ax_fuel.set_xlabel("time in episode (s)")
    for ax in (ax_speed, ax_fuel):
        ax.grid(alpha=0.3)

    net = sumolib.net.readNet(str(net_path), withInternal=True)
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            xs, ys = zip(*lane.getShape(), strict=True)
            ax_map.plot(xs, ys, color="0.75", linewidth=3.2 * 2.2, solid_capstyle="butt",
                        zorder=1)
    cmap = plt.get_cmap("viridis")
    for vehicle in snapshot:
        heading = np.radians(90.0 - vehicle["angle"])
        front = np.array([vehicle["x"], vehicle["y"]])
        along = np.array([np.cos(heading), np.sin(heading)])
        across = np.array([-along[1], along[0]]) * 0.9
        rear = front - along * 5.0
        corners = [front + across, front - across, rear - across, rear + across]
        is_cav = vehicle["cav"]
        ax_map.add_patch(
            Polygon(
                corners,
                closed=True,
                facecolor=cmap(vehicle["speed"] / 15.0),
                edgecolor="red" if is_cav else "black",
                linewidth=1.5 if is_cav else 0.5,
                zorder=3,
            )
        )
    scalar = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0.0, 15.0))
    fig.colorbar(scalar, ax=ax_map, label="speed (m/s)", shrink=0.8)
    ax_map.set_aspect("equal")
    ax_map.set_xlim(-60, 60)
    ax_map.set_ylim(-60, 60)
    when = f" at t = {snapshot_time_s:.1f} s" if snapshot_time_s is not None else ""
    ax_map.set_title(f"junction{when} (CAVs outlined red)")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
