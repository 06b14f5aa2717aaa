"""``cav-bag``: look into and repair bags recorded by the stack.

- ``cav-bag info BAG [--set NAME=VALUE ...]``: the run that recorded the bag (run id, the spec it
  is decoded with, the configuration) and the episodes it decodes into (seed, steps, return,
  collisions, fallback slot-steps, how it ended). ``--set`` gives the configuration of a bag
  recorded before bags carried their spec; on a bag that carries one, a contradicting value is an
  error naming both, and a name that is no configuration value is refused, naming it. A bag
  without a message, or without a spec and a step (a run stopped during bring-up, say by
  Ctrl-C), is said to be empty, and why; one with a spec and no step, that its run stopped
  before the first step;
- ``cav-bag render BAG [--episode K] --out FILE.gif|FILE.mp4 [--still FILE.png]``: the top-down
  animation of the bag's ``K``-th episode (0: its first), one frame per state, from the bag's
  messages only (:mod:`viz.render`); ``--still`` also writes its busiest frame (most vehicles)
  as a PNG. Both outputs are checked writable before anything is drawn; an episode the bag
  holds only in part is drawn with a warning, and the summary line says how it ends;
- ``cav-bag recover BAG [--out DIR] [--overwrite]``: rebuild a complete bag from one whose
  recorder was killed (no ``metadata.yaml``), keeping every message that reached the disk. It
  fails (exit 1) when nothing is recoverable; running it again leaves a recovery of the same
  source file as it is and redoes one taken from an earlier state of it (e.g. while it was still
  recorded). An output that holds the recovery of another run (a second recording at the same
  path) is refused (exit 2) unless ``--overwrite``. It warns when the bag looks still being
  recorded.

A bag whose ``.mcap`` was cut short (it has a ``metadata.yaml`` but no MCAP end magic) is
refused by ``info`` and ``render`` with a pointer to ``cav-bag recover``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bags.decode import BagError, read_bag
from msgs_schema import topics
from sim_bridge.bags import (
    RecoveryError,
    RecoveryRefusedError,
    bag_message_counts,
    recover_bag,
    truncation_hint,
)
from sim_bridge.config import EnvConfig, parse_overrides, recorded_values


def _message_counts(bag: Path) -> dict[str, int]:
    """Messages per topic of a bag; :class:`BagError` where it cannot be read (for one without
    ``metadata.yaml``, :func:`bags.decode.read_bag`'s, which names the repair)."""
    if not (bag / "metadata.yaml").exists():
        read_bag(bag)  # raises the BagError that names the fault and its repair
    try:
        return bag_message_counts(bag)
    except Exception as exc:  # rosbags raises several types for damaged files
        raise BagError(f"bag {bag} cannot be read: {type(exc).__name__}: {exc}") from exc


def _overrides(pairs: list[str]) -> dict[str, object]:
    """``--set`` pairs, refusing malformed pairs and names that are no configuration value
    (``ValueError`` naming them), as the other commands do."""
    overrides = parse_overrides(pairs)
    try:
        EnvConfig.from_kwargs(**overrides)
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from exc
    return overrides


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``cav-bag`` and its subcommands."""
    parser = argparse.ArgumentParser(prog="cav-bag", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="the run and the episodes in a bag")
    info.add_argument("bag", type=Path, help="the bag folder")
    info.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                      help="configuration of a bag without a spec (older bags; repeatable; "
                           "default: none)")
    render = sub.add_parser("render", help="animate an episode of a bag (GIF or MP4)")
    render.add_argument("bag", type=Path, help="the bag folder")
    render.add_argument("--episode", type=int, default=0,
                        help="which of the bag's episodes (0: the first it holds; default: "
                             "%(default)s)")
    render.add_argument("--out", type=Path, required=True,
                        help="FILE.gif or FILE.mp4 (required)")
    render.add_argument("--still", type=Path,
                        help="also write the busiest frame (most vehicles) to this PNG "
                             "(default: none)")
    recover = sub.add_parser("recover", help="rebuild a bag whose recorder was killed")
    recover.add_argument("bag", type=Path, help="the bag folder")
    recover.add_argument("--out", type=Path,
                         help="folder of the recovered bag (default: BAG-recovered)")
    recover.add_argument("--overwrite", action="store_true",
                         help="replace an earlier recovery in --out even if it holds another "
                              "run (a second recording at the same path) or more messages")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="cav-bag: %(message)s")
    if args.command == "render":
        # matplotlib, PIL and ffmpeg load only for render (info and recover stay quick)
        from viz.render import RenderError
        from viz.render import render as render_bag  # (the same reason)

        try:
            rendered = render_bag(args.bag, args.out, args.episode, args.still)
        except RenderError as exc:
            print(f"cav-bag: {exc}", file=sys.stderr)
            return 1
        print(f"wrote {args.out}: episode {args.episode} of {args.bag}, {rendered.frames} frames "
              f"({rendered.ending})"
              + (f"; busiest frame in {args.still}" if args.still else ""))
        return 0
    if args.command == "recover":
        try:
            report = recover_bag(args.bag, args.out, overwrite=args.overwrite)
        except RecoveryRefusedError as exc:
            print(f"cav-bag: {exc}", file=sys.stderr)
            return 2
        except RecoveryError as exc:
            print(f"cav-bag: {exc}", file=sys.stderr)
            return 1
        for warning in report.warnings:
            print(f"cav-bag: warning: {warning}", file=sys.stderr)
        if report.already:
            print(f"{report.recovered} already holds the recovery of {args.bag} as it is now "
                  f"({report.messages} messages); left as it is")
        elif report.replaced_run is not None:
            print(f"recovered {report.messages} messages from {args.bag} into {report.recovered}"
                  f", replacing (--overwrite) the recovery of another recording there, run "
                  f"{report.replaced_run} ({report.replaced} messages)")
        elif report.replaced is not None:
            print(f"recovered {report.messages} messages from {args.bag} into {report.recovered}"
                  f", replacing a stale recovery of an earlier state of it "
                  f"({report.replaced} messages)")
        else:
            print(f"recovered {report.messages} messages from {args.bag} into {report.recovered}")
        return 0
    try:
        overrides = _overrides(args.set)
        if (hint := truncation_hint(args.bag)) is not None:
            raise BagError(hint)
        counts = _message_counts(args.bag)
        if not counts.get(topics.SPEC_TOPIC) and not counts.get(topics.STEP_TOPIC):
            # Nothing to decode: say why rather than decode it as a bag from before specs.
            if not sum(counts.values()):
                print(f"{args.bag}: empty: no message was recorded (the run stopped before the "
                      "bridge published anything, e.g. Ctrl-C during bring-up)")
            else:
                print(f"{args.bag}: no spec and no step in the bag, only "
                      f"{sum(counts.values())} other message(s): the run stopped before the "
                      "bridge published its spec (e.g. Ctrl-C during bring-up)")
            return 0
        contents = read_bag(args.bag, overrides=overrides)
    except (BagError, ValueError) as exc:
        print(f"cav-bag: {exc}", file=sys.stderr)
        return 1
    run = contents.run
    if run is None:
        print(f"{args.bag}: no spec in the bag (an older recording); decoded with the "
              "configuration given")
    else:
        recorded = recorded_values(run.flat_config())
        warmup = (f", {recorded.get('warmup_steps')} warm-up steps driven by "
                  f"{recorded.get('warmup_driver')}" if recorded.get("warmup_steps") else "")
        print(f"{args.bag}: run {run.run_id}, road side {run.spec.road_side}, density "
              f"{recorded.get('density_veh_h_lane')} veh/h/lane{warmup}")
    print(f"  spec: {contents.spec.to_json()}")
    episodes = contents.episodes
    print(f"  {len(episodes)} complete episode(s)")
    if not counts.get(topics.STEP_TOPIC):
        print("  no step was recorded: the run stopped before the bridge's first step")
    for k, ep in enumerate(episodes):
        end = "terminated" if ep.terminated else "truncated" if ep.truncated else "?"
        print(f"  episode {k}: seed {ep.seed}, {ep.length} steps, return {ep.reward.sum():.2f}, "
              f"collisions {int(ep.collisions.sum())}, fallback slot-steps "
              f"{int(ep.fallback.sum())}, {end}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
