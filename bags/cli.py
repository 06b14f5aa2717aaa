"""``cav-bag``: look into and repair bags recorded by the stack.

- ``cav-bag info BAG [--set NAME=VALUE ...]``: the run that recorded the bag (run id, the spec it
  is decoded with, the configuration) and the episodes it decodes into (seed, steps, return,
  collisions, fallback slot-steps, how it ended). ``--set`` gives the configuration of a bag
  recorded before bags carried their spec; on a bag that carries one, a contradicting value is an
  error naming both, and a name that is no configuration value is refused, naming it;
- ``cav-bag render BAG [--episode K] --out FILE.gif|FILE.mp4 [--still FILE.png]``: the top-down
  animation of the bag's ``K``-th episode (0: its first), one frame per state, from the bag's
  messages only (:mod:`viz.render`); ``--still`` also writes its busiest frame (most vehicles)
  as a PNG. Both outputs are checked writable before anything is drawn; an episode the bag
  holds only in part is drawn with a warning, and the summary line says how it ends;
- ``cav-bag recover BAG [--out DIR]``: rebuild a complete bag from one whose recorder was killed
  (no ``metadata.yaml``), keeping every message that reached the disk. It fails (exit 1) when
  nothing is recoverable; running it again leaves a recovery of the same source file as it is
  and redoes one taken from an earlier state of it (e.g. while it was still recorded). It warns
  when the bag looks still being recorded.

A bag whose ``.mcap`` was cut short (it has a ``metadata.yaml`` but no MCAP end magic) is
refused by ``info`` and ``render`` with a pointer to ``cav-bag recover``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from bags.decode import BagError, read_bag
from sim_bridge.bags import RecoveryError, recover_bag, truncation_hint
from sim_bridge.config import EnvConfig, parse_overrides


def _overrides(pairs: list[str]) -> dict[str, object]:
    """``--set`` pairs, refusing malformed pairs and names that are no configuration value
    (``ValueError`` naming them), as the other commands do."""
    overrides = parse_overrides(pairs)
    try:
        EnvConfig.from_kwargs(**overrides)
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from exc
    return overrides


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cav-bag", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="the run and the episodes in a bag")
    info.add_argument("bag", type=Path)
    info.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                      help="configuration of a bag without a spec (older bags)")
    render = sub.add_parser("render", help="animate an episode of a bag (GIF or MP4)")
    render.add_argument("bag", type=Path)
    render.add_argument("--episode", type=int, default=0,
                        help="which of the bag's episodes (0: the first it holds)")
    render.add_argument("--out", type=Path, required=True, help="FILE.gif or FILE.mp4")
    render.add_argument("--still", type=Path,
                        help="also write the busiest frame (most vehicles) to this PNG")
    recover = sub.add_parser("recover", help="rebuild a bag whose recorder was killed")
    recover.add_argument("bag", type=Path)
    recover.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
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
            report = recover_bag(args.bag, args.out)
        except RecoveryError as exc:
            print(f"cav-bag: {exc}", file=sys.stderr)
            return 1
        for warning in report.warnings:
            print(f"cav-bag: warning: {warning}", file=sys.stderr)
        if report.already:
            print(f"{report.recovered} already holds the recovery of {args.bag} as it is now "
                  f"({report.messages} messages); left as it is")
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
        contents = read_bag(args.bag, overrides=overrides)
    except (BagError, ValueError) as exc:
        print(f"cav-bag: {exc}", file=sys.stderr)
        return 1
    run = contents.run
    if run is None:
        print(f"{args.bag}: no spec in the bag (an older recording); decoded with the "
              "configuration given")
    else:
        shield = "on" if run.spec.shielded else "off"
        print(f"{args.bag}: run {run.run_id}, safety shield {shield}, density "
              f"{run.flat_config().get('density_veh_h_lane')} veh/h/lane")
    print(f"  spec: {contents.spec.to_json()}")
    episodes = contents.episodes
    print(f"  {len(episodes)} complete episode(s)")
    for k, ep in enumerate(episodes):
        end = "terminated" if ep.terminated else "truncated" if ep.truncated else "?"
        print(f"  episode {k}: seed {ep.seed}, {ep.length} steps, return {ep.reward.sum():.2f}, "
              f"collisions {int(ep.collisions.sum())}, fallback slot-steps "
              f"{int(ep.fallback.sum())}, {end}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
