"""``cav-bag render``: the top-down animation of one recorded episode, from the bag's messages only.

Everything drawn comes out of the bag: the road from the latched ``/intersection/road``, each
state's vehicles (boxes of their size and heading, coloured by role: human, or the road side's
state of a CAV's slot, or the fallback) from ``/intersection/markers``, the episode and step from
``/intersection/step`` and the mean speed, mean fuel rate and vehicle count from
``/intersection/metrics``. One frame per state of the episode (step 0, the reset, included), at
the scenario's step length (10 frames/s: real time), with a progress bar. A bag recorded with
the recorder's markers off cannot be animated; that is an error naming the missing topic.
Both outputs (``--out`` and ``--still``) are checked writable before anything is drawn; an
episode that the bag holds only in part (it does not end terminated or truncated, or does not
start at step 0: a recording cut short) is drawn with a warning saying so (:class:`Rendered`).
A bag whose ``.mcap`` was cut short (no MCAP end magic) is an error pointing at ``cav-bag
recover``.

Frames are drawn with Pillow on a fixed palette (every colour drawn is in it, so a GIF keeps
them exactly); ``.gif`` is written by Pillow, ``.mp4`` (H.264) by the ``ffmpeg`` that
``imageio-ffmpeg`` ships. :func:`draw_frame` returns, beside the image, the pixel polygon of every
vehicle it drew and the view that maps pixels back to metres (tests check them against the bag).
"""

from __future__ import annotations

import logging
import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from PIL import Image, ImageDraw, ImageFont

from cav_core.spec import RunDescription
from msgs_schema import topics
from msgs_schema.records import StepStatus, decode_step_status, from_time
from msgs_schema.scene import (
    CAV,
    DEFERRED,
    FALLBACK,
    GRANTED,
    HELD,
    HUMAN,
    ROLE_COLOURS,
    RoadGeometry,
    VehicleBox,
    decode_road_markers,
    decode_vehicle_markers,
)
from sim_bridge.bags import bag_topics, read_messages, truncation_hint

log = logging.getLogger(__name__)

MAP_PX = 720
"""Side of the square top-down view, pixels."""
PANEL_PX = 96
"""Height of the text and progress panel under the view, pixels."""
BACKGROUND = (28, 30, 34)
LANE = (90, 90, 95)
JUNCTION_FILL = (70, 70, 75)
JUNCTION_EDGE = (200, 200, 60)
STOP_LINE = (245, 245, 245)
TEXT = (235, 235, 235)
DIM_TEXT = (160, 160, 165)
OUTLINE = (0, 0, 0)
BAR_BACK = (60, 60, 66)
PALETTE: tuple[tuple[int, int, int], ...] = (
    BACKGROUND, LANE, JUNCTION_FILL, JUNCTION_EDGE, STOP_LINE, TEXT, DIM_TEXT, OUTLINE, BAR_BACK,
    *dict.fromkeys(ROLE_COLOURS.values()),
)
"""Every colour a frame holds (GIF frames are mapped onto it, so none is approximated)."""
LEGEND = ((HUMAN, "human"), (CAV, "CAV"), (HELD, "held"), (GRANTED, "granted"),
          (DEFERRED, "SUMO until taken over"), (FALLBACK, "fallback"))


class RenderError(RuntimeError):
    """A bag that cannot be animated; the message names it and says why."""


@dataclass(frozen=True)
class State:
    """What one frame shows: a state of the episode as the bag recorded it."""

    stamp_ns: int
    status: StepStatus
    boxes: tuple[VehicleBox, ...]
    mean_speed_mps: float = math.nan
    mean_fuel_ml_s: float = math.nan
    vehicles: int = 0


@dataclass(frozen=True)
class Episode:
    """One episode of a bag: its road, its states in order, the scenario's step length."""

    road: RoadGeometry
    states: tuple[State, ...]
    step_length_s: float
    collisions: tuple[int, ...] = field(default=())
    """Collision events up to and including each state."""

    @property
    def incomplete(self) -> str | None:
        """Why the bag holds only part of the episode (``None``: from step 0 to its end)."""
        if not self.states:
            return "it has no states"
        first, last = self.states[0].status, self.states[-1].status
        why = []
        if first.step != 0:
            why.append(f"it starts at step {first.step}, not at the reset (step 0)")
        if not (last.terminated or last.truncated):
            why.append(f"it ends at step {last.step} without terminating or being truncated "
                       "(the recording stopped during the episode)")
        return "; ".join(why) or None

    @property
    def ending(self) -> str:
        """How the episode ends in the bag, in words."""
        last = self.states[-1].status if self.states else None
        if last is None:
            return "no states"
        if last.terminated:
            return f"terminated at step {last.step}"
        if last.truncated:
            return f"truncated at step {last.step}"
        return f"INCOMPLETE: last state step {last.step}"


@dataclass(frozen=True)
class Rendered:
    """What :func:`render` wrote: frames, and whether the bag held the whole episode."""

    frames: int
    ending: str
    """``terminated at step S``, ``truncated at step S`` or ``INCOMPLETE: ...``."""
    incomplete: str | None = None
    """Why the episode drawn is only part of one (``None``: all of it)."""


def read_episode(bag: Path, episode: int = 0) -> Episode:
    """The ``episode``-th episode recorded in ``bag`` (0: the first one it holds), every state
    of it from step 0 that has its step status and its markers (a policy-driven warm-up's
    states, at negative steps, are in the bag but not the episode's)."""
    bag = Path(bag)
    if not (bag / "metadata.yaml").exists():
        raise RenderError(f"bag {bag} has no metadata.yaml (not a bag, or a killed recorder's: "
                          "repair it with `cav-bag recover`)")
    if (hint := truncation_hint(bag)) is not None:
        raise RenderError(hint)
    road = None
    step_length_s = 0.1
    by_stamp: dict[int, dict[str, Any]] = defaultdict(dict)
    wanted = {topics.ROAD_TOPIC, topics.MARKERS_TOPIC, topics.METRICS_TOPIC, topics.STEP_TOPIC,
              topics.SPEC_TOPIC}
    try:
        present = bag_topics(bag)
        for needed in (topics.ROAD_TOPIC, topics.MARKERS_TOPIC, topics.STEP_TOPIC):
            if needed not in present:
                raise RenderError(f"bag {bag} has no {needed} (recorded with the recorder's "
                                  "markers off?): nothing to draw")
        for topic, msg in read_messages(bag, wanted):
            if topic == topics.ROAD_TOPIC:
                road = decode_road_markers(msg)
            elif topic == topics.MARKERS_TOPIC:
                frame = decode_vehicle_markers(msg)
                by_stamp[frame.stamp_ns]["boxes"] = frame.boxes
            elif topic == topics.METRICS_TOPIC:
                by_stamp[from_time(msg.header.stamp)]["metrics"] = msg.vector
            elif topic == topics.STEP_TOPIC:
                status = decode_step_status(msg)
                by_stamp[status.stamp_ns]["status"] = status
            elif topic == topics.SPEC_TOPIC:
                step_length_s = RunDescription.from_json(msg.data, str(bag)).spec.step_length_s
    except RenderError:
        raise
    except Exception as exc:  # rosbags and the decoders raise several types for damaged data
        raise RenderError(f"bag {bag} cannot be read: {type(exc).__name__}: {exc}") from exc
    if road is None:
        raise RenderError(f"bag {bag} holds no {topics.ROAD_TOPIC} message")
    complete = sorted(s for s in by_stamp.items() if {"status", "boxes"} <= s[1].keys())
    episodes = list(dict.fromkeys(entry["status"].episode for _, entry in complete))
    if not 0 <= episode < len(episodes):
        raise RenderError(f"bag {bag} holds {len(episodes)} episode(s) with markers; "
                          f"there is no episode {episode}")
    chosen = episodes[episode]
    states = []
    collisions, seen = [], 0
    for stamp, entry in complete:
        status = entry["status"]
        if status.episode != chosen or status.step < 0:  # a policy-driven warm-up's states
            continue
        metrics = entry.get("metrics")
        states.append(State(
            stamp, status, entry["boxes"],
            *((metrics.x, metrics.y, int(metrics.z)) if metrics is not None else ()),
        ))
        seen += status.collisions
        collisions.append(seen)
    return Episode(road, tuple(states), step_length_s, tuple(collisions))


@dataclass(frozen=True)
class View:
    """The map from the junction frame (m) to pixels of the top-down view (y up on screen)."""

    half_extent_m: float
    size_px: int = MAP_PX

    @property
    def scale(self) -> float:
        return self.size_px / (2.0 * self.half_extent_m)

    def to_px(self, x: float, y: float) -> tuple[float, float]:
        return (x + self.half_extent_m) * self.scale, (self.half_extent_m - y) * self.scale

    def to_world(self, px: float, py: float) -> tuple[float, float]:
        return px / self.scale - self.half_extent_m, self.half_extent_m - py / self.scale

    @classmethod
    def of_road(cls, road: RoadGeometry) -> View:
        """A view just wide enough for every lane."""
        reach = max((max(abs(x), abs(y)) + lane.width_m for lane in road.lanes
                     for x, y in lane.points), default=60.0)
        return cls(half_extent_m=math.ceil(reach))


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


@dataclass
class Drawing:
    """A drawn frame: the image and the pixel polygon of each vehicle drawn (by vehicle id)."""

    image: Image.Image
    polygons: dict[str, list[tuple[float, float]]]


def draw_road(road: RoadGeometry, view: View) -> Image.Image:
    """The static part of every frame."""
    image = Image.new("RGB", (view.size_px, view.size_px + PANEL_PX), BACKGROUND)
    draw = ImageDraw.Draw(image)
    draw.fontmode = "1"  # no antialiasing: every pixel keeps a palette colour
    for lane in road.lanes:
        width = max(1, round(lane.width_m * view.scale))
        draw.line([view.to_px(x, y) for x, y in lane.points], fill=LANE, width=width)
    if road.junction_outline:
        outline = [view.to_px(x, y) for x, y in road.junction_outline]
        draw.polygon(outline, fill=JUNCTION_FILL, outline=JUNCTION_EDGE)
    for a, b in road.stop_lines:
        draw.line([view.to_px(*a), view.to_px(*b)], fill=STOP_LINE, width=2)
    return image


def draw_frame(
    background: Image.Image, view: View, state: State, index: int, total: int,
    collisions: int = 0, step_length_s: float = 0.1,
) -> Drawing:
    """One frame: ``background`` (from :func:`draw_road`) with the state's vehicles, the text
    panel (episode, step, time, mean speed and fuel, vehicles, collisions so far), the legend
    and a progress bar at ``index`` of ``total`` frames."""
    image = background.copy()
    draw = ImageDraw.Draw(image)
    draw.fontmode = "1"  # no antialiasing: every pixel keeps a palette colour
    small, large = _font(12), _font(16)
    polygons = {}
    for box in state.boxes:
        polygon = [view.to_px(x, y) for x, y in box.corners()]
        draw.polygon(polygon, fill=ROLE_COLOURS[box.role], outline=OUTLINE)
        polygons[box.vehicle_id] = polygon
        if box.slot >= 0:
            px, py = view.to_px(box.x_m, box.y_m)
            draw.text((px + 6, py - 16), str(box.slot), fill=TEXT, font=small)
    status = state.status
    top = view.size_px
    speed = "-" if math.isnan(state.mean_speed_mps) else f"{state.mean_speed_mps:5.2f}"
    fuel = "-" if math.isnan(state.mean_fuel_ml_s) else f"{state.mean_fuel_ml_s:4.2f}"
    draw.text((10, top + 6), f"episode {status.episode} (seed {status.seed})   step "
              f"{status.step}   t = {status.step * step_length_s:5.1f} s", fill=TEXT, font=large)
    draw.text((10, top + 28), f"mean speed {speed} m/s   fuel {fuel} ml/s   vehicles "
              f"{state.vehicles}   collisions {collisions}", fill=TEXT, font=large)
    x = 10
    for role, name in LEGEND:
        draw.rectangle((x, top + 54, x + 12, top + 66), fill=ROLE_COLOURS[role], outline=OUTLINE)
        draw.text((x + 16, top + 53), name, fill=DIM_TEXT, font=small)
        x += 26 + round(draw.textlength(name, font=small))
    bar = (10, top + 76, view.size_px - 10, top + 88)
    draw.rectangle(bar, fill=BAR_BACK)
    done = bar[0] + (bar[2] - bar[0]) * (index + 1) / max(total, 1)
    draw.rectangle((bar[0], bar[1], done, bar[3]), fill=ROLE_COLOURS[CAV])
    return Drawing(image, polygons)


def _palette_image() -> Image.Image:
    palette = Image.new("P", (1, 1))
    flat = [c for rgb in PALETTE for c in rgb]
    palette.putpalette(flat + flat[:3] * (256 - len(PALETTE)))
    return palette


def check_output(path: Path, flag: str) -> None:
    """Raise :class:`RenderError` naming ``flag`` unless a file can be written at ``path``
    (its folder is created if missing, as rendering would; nothing else is left behind)."""
    path = Path(path)
    if path.is_dir():
        raise RenderError(f"{flag} {path}: is a folder, not a file")
    existed = path.exists()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("ab"):
            pass
    except OSError as exc:
        raise RenderError(f"{flag} {path}: cannot be written ({exc.strerror or exc})") from exc
    if not existed:
        os.unlink(path)


def render_episode(
    bag: Path, out: Path, episode: int = 0, still: Path | None = None
) -> int:
    """Write the animation of the bag's ``episode`` to ``out`` (``.gif`` or ``.mp4``), and its
    busiest frame (the first with the most vehicles) to ``still`` (a PNG) if given. Returns the
    number of frames written (:func:`render` says whether the episode was whole too)."""
    return render(bag, out, episode, still).frames


def render(bag: Path, out: Path, episode: int = 0, still: Path | None = None) -> Rendered:
    """:func:`render_episode`, returning how the episode ends and, with a warning logged,
    whether the bag holds only part of it. Both outputs are checked before anything is read or
    drawn (:class:`RenderError` naming ``--out`` or ``--still``)."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise RenderError(f"--out {out}: the animation must be a .gif or an .mp4")
    if still is not None:
        still = Path(still)
        if still.suffix.lower() not in Image.registered_extensions():
            raise RenderError(f"--still {still}: not an image file name (use .png)")
        if still.resolve() == out.resolve():
            raise RenderError(f"--still {still}: the same file as --out")
    check_output(out, "--out")
    if still is not None:
        check_output(still, "--still")
    recorded = read_episode(bag, episode)
    if not recorded.states:
        raise RenderError(f"bag {bag}: episode {episode} has no states to draw")
    incomplete = recorded.incomplete
    if incomplete is not None:
        log.warning("bag %s: episode %d is incomplete: %s; drawing the %d state(s) it holds",
                    bag, episode, incomplete, len(recorded.states))
    view = View.of_road(recorded.road)
    background = draw_road(recorded.road, view)
    total = len(recorded.states)
    frames = (
        draw_frame(background, view, state, k, total, recorded.collisions[k],
                   recorded.step_length_s).image
        for k, state in enumerate(recorded.states)
    )
    frame_ms = round(recorded.step_length_s * 1000)
    busiest = max(range(total), key=lambda k: (len(recorded.states[k].boxes), -k))
    kept_still = None
    try:
        if suffix == ".gif":
            palette = _palette_image()
            indexed = []
            for k, image in enumerate(frames):
                if k == busiest:
                    kept_still = image
                indexed.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
            indexed[0].save(out, save_all=True, append_images=indexed[1:], duration=frame_ms,
                            loop=0, optimize=False, disposal=1)
        else:
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(
                str(out), (view.size_px, view.size_px + PANEL_PX), fps=1000.0 / frame_ms,
                codec="libx264", macro_block_size=16, quality=7,
            )
            writer.send(None)
            try:
                for k, image in enumerate(frames):
                    if k == busiest:
                        kept_still = image
                    writer.send(image.tobytes())
            finally:
                writer.close()
    except OSError as exc:
        raise RenderError(f"--out {out}: cannot be written ({exc})") from exc
    if still is not None and kept_still is not None:
        try:
            kept_still.save(still)
        except OSError as exc:
            raise RenderError(f"--still {still}: cannot be written ({exc}); the animation is "
                              f"in {out}") from exc
    return Rendered(total, recorded.ending, incomplete)
