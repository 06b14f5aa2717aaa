"""Faults a new user hit with the command-line tools, each with its clear refusal or description.

- ``cav-compare --add`` of a run whose density or protocol no cell of the run has is refused,
  naming the file's protocol and the run's (it was dropped from the table without a word); a run
  whose protocol a cell runs under another name (``--protocols cold --set episode_steps=50``) is
  placed in that cell;
- ``cav-bag recover`` into an output that holds the recovery of another run (a second recording
  at the same path) is refused unless ``--overwrite``; a later state of the same run is redone
  as before;
- ``cav-bag info`` says a bag is empty, and why, instead of calling it an older recording;
- every option of ``cav-eval``, ``cav-compare``, ``cav-report``, ``cav-bag`` and
  ``cav-scenario`` has a help line, with its default where it has one, and no help text names an
  issue number.
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from rosbags.rosbag2 import Reader

from cav_core.seeds import REPORT_FIRST
from msgs_schema import topics
from msgs_schema.topics import TopicSpec
from sim_bridge.bags import TYPESTORE, BagWriter
from sim_bridge.config import EnvConfig

String = TYPESTORE.types["std_msgs/msg/String"]
Time = TYPESTORE.types["builtin_interfaces/msg/Time"]


def _stderr_lines(text: str, prog: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith(f"{prog}:")]


# ------------------------------------------------------------------ cav-compare --add
def _stored_run(path: Path, seeds: range, **config: Any) -> Path:
    """A cav-eval-like JSON: the configuration and one record per seed."""
    report = {"config": EnvConfig.from_kwargs(**config).as_dict(),
              "episodes": [{"seed": s, "avg_speed_mps": 10.0 + 0.1 * k}
                           for k, s in enumerate(seeds)]}
    path.write_text(json.dumps(report))
    return path


@pytest.fixture
def no_cells(monkeypatch: pytest.MonkeyPatch) -> None:
    """Running any cell is a failure: a refusal of --add comes before the episodes run."""
    from experiments import compare

    def trip(*args: object, **kwargs: object) -> None:
        raise AssertionError("the cells were run before --add was checked")

    monkeypatch.setattr(compare, "ProcessPoolExecutor", trip)


@pytest.mark.usefixtures("no_cells")
@pytest.mark.parametrize(
    ("config", "flags", "named"),
    [
        ({"episode_steps": 50}, ["--protocols", "cold"],
         ["continuous:5 with warmup_steps=0 (50 steps after 0 warm-up steps)",
          "cold (200 steps after 0 warm-up steps)"]),
        ({"warmup_steps": 300}, ["--protocols", "cold,continuous:20"],
         ["warm (200 steps after 300 warm-up steps driven by policy)", "cold (200 steps",
          "continuous:20 (200 steps after 600 warm-up steps driven by policy)"]),
        ({"warmup_steps": 300, "warmup_driver": "sumo"}, ["--protocols", "warm"],
         ["warm (200 steps after 300 warm-up steps driven by sumo)",
          "warm (200 steps after 300 warm-up steps driven by policy)"]),
        ({"density": 300, "warmup_steps": 300}, ["--densities", "150"],
         ["300 veh/h/lane", "150 veh/h/lane warm"]),
    ],
    ids=["episode-steps", "warm-vs-cold", "warm-up-driver", "density"],
)
def test_compare_refuses_an_added_run_no_cell_has_naming_both_protocols(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], config: dict[str, Any],
    flags: list[str], named: list[str],
) -> None:
    from experiments import compare

    stored = _stored_run(tmp_path / "run.json", range(REPORT_FIRST, REPORT_FIRST + 2), **config)
    out = tmp_path / "cmp"
    assert compare.main(["--policies", "accelerate", "--episodes", "2", "--workers", "1",
                         *flags, "--add", f"mine={stored}", "--out", str(out)]) == 2
    lines = _stderr_lines(capsys.readouterr().err, "cav-compare")
    assert len(lines) == 1, lines
    assert f"--add mine: {stored}" in lines[0]
    for text in named:
        assert text in lines[0], lines[0]
    assert not out.exists()


@pytest.mark.usefixtures("no_cells")
def test_compare_refuses_added_runs_of_other_seeds_or_labels_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from experiments import compare

    other = _stored_run(tmp_path / "other.json", range(900, 902), warmup_steps=300)
    same = _stored_run(tmp_path / "same.json", range(REPORT_FIRST, REPORT_FIRST + 2),
                       warmup_steps=300)
    out = tmp_path / "cmp"
    base = ["--policies", "accelerate,sumo", "--episodes", "2", "--densities", "150",
            "--out", str(out)]
    for add, named in (
        ([f"k={other}"],
         f"its seeds 900..901 are not the cells' {REPORT_FIRST}..{REPORT_FIRST + 1}"),
        ([f"sumo={same}"], "row sumo is a policy of this run"),
        ([f"k={same}", f"k={same}"], "row k is added twice"),
    ):
        assert compare.main([*base, *[a for item in add for a in ("--add", item)]]) == 2
        lines = _stderr_lines(capsys.readouterr().err, "cav-compare")
        assert len(lines) == 1 and named in lines[0], lines
    assert not out.exists()


def test_added_runs_are_placed_by_what_their_cells_run() -> None:
    from experiments.compare import AddedRun, place_added_runs

    seeds = range(REPORT_FIRST, REPORT_FIRST + 2)
    records = [{"seed": s, "avg_speed_mps": 1.0} for s in seeds]

    def added(**config: Any) -> AddedRun:
        return AddedRun("a", Path("a.json"), records,
                        EnvConfig.from_kwargs(**config).as_dict())

    short = added(episode_steps=50)
    # Run as cold with --set episode_steps=50, or as continuous:5 with --set warmup_steps=0.
    assert place_added_runs([short], [150.0], ["warm", "cold"], {"episode_steps": 50},
                            ["sumo"], REPORT_FIRST, 2) == {(150.0, "cold"): [short]}
    assert place_added_runs([short], [150.0], ["continuous:5"], {"warmup_steps": 0},
                            ["sumo"], REPORT_FIRST, 2) == {(150.0, "continuous:5"): [short]}
    hour = added(density=300, episode_steps=36000, warmup_steps=600,
                 demand_duration_s=3660.1)  # what cav-eval --duration 3600 runs
    assert place_added_runs([hour], [150.0, 300.0], ["warm", "continuous:3600"], {},
                            ["sumo"], REPORT_FIRST, 2) == {(300.0, "continuous:3600"): [hour]}
    # One label for one run per density is one row across the densities (measure-zones.sh).
    warm_150, warm_300 = added(warmup_steps=300), added(density=300, warmup_steps=300)
    assert place_added_runs([warm_150, warm_300], [150.0, 300.0], ["warm"], {}, ["sumo"],
                            REPORT_FIRST, 2) == {(150.0, "warm"): [warm_150],
                                                 (300.0, "warm"): [warm_300]}


@pytest.mark.sumo
def test_compare_add_of_a_short_cav_eval_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The new user's case end to end: a real cav-eval JSON of 50-step episodes."""
    from experiments import compare
    from experiments.evaluate import main as eval_main

    stored = tmp_path / "short.json"
    assert eval_main(["--policy", "accelerate", "--episodes", "2", "--seed", str(REPORT_FIRST),
                      "--set", "episode_steps=50", "--json", str(stored)]) == 0
    capsys.readouterr()
    out = tmp_path / "cmp"
    base = ["--policies", "accelerate", "--densities", "150", "--episodes", "2", "--seed",
            str(REPORT_FIRST), "--workers", "1", "--add", f"short={stored}", "--out", str(out)]
    assert compare.main([*base, "--protocols", "cold"]) == 2
    lines = _stderr_lines(capsys.readouterr().err, "cav-compare")
    assert len(lines) == 1 and "continuous:5" in lines[0] and "cold (200 steps" in lines[0]
    assert not out.exists()

    assert compare.main([*base, "--protocols", "cold", "--set", "episode_steps=50"]) == 0
    capsys.readouterr()
    cells = json.loads((out / "results.json").read_text())["groups"][0]["cells"]
    assert list(cells) == ["accelerate", "short"]
    assert cells["short"]["config"]["episode_steps"] == 50
    assert cells["short"]["mean"]["avg_speed_mps"] == pytest.approx(
        cells["accelerate"]["mean"]["avg_speed_mps"])  # the same episodes, in or out of process


# ------------------------------------------------------------------ cav-bag recover: run id
STAMP = TopicSpec("/stamp", "builtin_interfaces/msg/Time")
SPEC = TopicSpec(topics.SPEC_TOPIC, "std_msgs/msg/String")


def _killed_bag(bag: Path, run_id: str | None, count: int) -> Path:
    """A bag at ``bag`` (replacing what is there) of run ``run_id`` (its spec message; none for
    ``None``) and ``count`` stamps, without ``metadata.yaml``: what a killed recorder leaves."""
    import shutil

    if bag.exists():
        shutil.rmtree(bag)
    writer = BagWriter(bag, (SPEC, STAMP) if run_id is not None else (STAMP,))
    if run_id is not None:
        text = json.dumps({"run_id": run_id, "spec": {}, "config": {}})
        writer.write(SPEC.name, 1, bytes(TYPESTORE.serialize_cdr(String(data=text), SPEC.msgtype)))
    for k in range(count):
        data = TYPESTORE.serialize_cdr(Time(sec=k, nanosec=0), STAMP.msgtype)
        writer.write(STAMP.name, 10**12 + k * 10**8, bytes(data))
    writer.close()
    (bag / "metadata.yaml").unlink()
    return bag


def _snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(folder.iterdir())}


def _message_count(bag: Path) -> int:
    with Reader(bag) as reader:
        return reader.message_count


def test_recover_refuses_to_replace_another_runs_recovery_unless_told(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import main

    bag = _killed_bag(tmp_path / "bag", "run-a", 40)
    out = Path(f"{bag}-recovered")
    assert main(["recover", str(bag)]) == 0
    assert "recovered 41 messages" in capsys.readouterr().out

    # A second run recorded at the same path, killed again.
    _killed_bag(bag, "run-b", 60)
    before = _snapshot(out)
    assert main(["recover", str(bag)]) == 2
    captured = capsys.readouterr()
    lines = _stderr_lines(captured.err, "cav-bag")
    assert len(lines) == 1, captured.err
    assert "run-a" in lines[0] and "run-b" in lines[0] and "--overwrite" in lines[0]
    assert "earlier state" not in captured.out + captured.err
    assert _snapshot(out) == before and _message_count(out) == 41
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "bag-recovered"]

    assert main(["recover", str(bag), "--overwrite"]) == 0
    said = capsys.readouterr().out
    assert "recovered 61 messages" in said and "run run-a" in said and "41 messages" in said
    assert "earlier state" not in said
    assert _message_count(out) == 61

    # A later state of the same run is redone without --overwrite, as before.
    _killed_bag(bag, "run-b", 80)
    assert main(["recover", str(bag)]) == 0
    said = capsys.readouterr().out
    assert "recovered 81 messages" in said and "earlier state" in said
    # ... and so is one whose earlier recovery held no spec yet (taken during bring-up).
    _killed_bag(bag, None, 5)
    assert main(["recover", str(bag), "--out", str(tmp_path / "early")]) == 0
    _killed_bag(bag, "run-c", 10)
    assert main(["recover", str(bag), "--out", str(tmp_path / "early")]) == 0
    assert "recovered 11 messages" in capsys.readouterr().out


def test_recover_bag_refuses_another_run_with_recovery_refused(tmp_path: Path) -> None:
    from sim_bridge.bags import RecoveryRefusedError, recover_bag

    bag = _killed_bag(tmp_path / "bag", "run-a", 10)
    recover_bag(bag)
    _killed_bag(bag, None, 30)  # another recording (no spec at all): not a later state of run-a
    with pytest.raises(RecoveryRefusedError, match="run-a"):
        recover_bag(bag)
    report = recover_bag(bag, overwrite=True)
    assert report.messages == 30 and report.replaced == 11 and report.replaced_run == "run-a"


# ------------------------------------------------------------------ cav-bag info: empty bag
def test_info_says_a_bag_is_empty_and_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import main

    empty = tmp_path / "empty"
    BagWriter(empty, tuple(topics.contract_topics())).close()  # Ctrl-C during bring-up
    assert main(["info", str(empty)]) == 0
    captured = capsys.readouterr()
    assert "older recording" not in captured.out + captured.err
    assert f"{empty}: empty: no message was recorded" in captured.out
    assert "the run stopped before the bridge published" in captured.out

    clock_only = tmp_path / "clock-only"  # no spec, no step: the same story, not an old bag
    writer = BagWriter(clock_only, tuple(topics.contract_topics()))
    clock = TYPESTORE.types["rosgraph_msgs/msg/Clock"](clock=Time(sec=0, nanosec=0))
    writer.write(topics.CLOCK_TOPIC, 1,
                 bytes(TYPESTORE.serialize_cdr(clock, "rosgraph_msgs/msg/Clock")))
    writer.close()
    assert main(["info", str(clock_only)]) == 0
    captured = capsys.readouterr()
    assert "older recording" not in captured.out + captured.err
    assert "no spec and no step" in captured.out and "before the bridge published" in captured.out


def test_info_says_when_a_run_stopped_before_its_first_step(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bags.cli import main
    from bags.decode import default_scenario_spec
    from cav_core.spec import RunDescription

    bag = tmp_path / "spec-only"
    writer = BagWriter(bag, tuple(topics.contract_topics()))
    text = RunDescription("run-x", default_scenario_spec(), EnvConfig().as_dict()).to_json()
    writer.write(SPEC.name, 1, bytes(TYPESTORE.serialize_cdr(String(data=text), SPEC.msgtype)))
    writer.close()
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "run run-x" in out and "0 complete episode(s)" in out
    assert "no step was recorded" in out


# ------------------------------------------------------------------ help of every option
def _parsers() -> dict[str, argparse.ArgumentParser]:
    from bags.cli import build_parser as bag_parser
    from experiments.compare import build_parser as compare_parser
    from experiments.evaluate import build_parser as eval_parser
    from experiments.methods import build_parser as report_parser
    from sim_bridge.scenario import build_parser as scenario_parser

    builders: dict[str, Callable[[], argparse.ArgumentParser]] = {
        "cav-eval": eval_parser, "cav-compare": compare_parser, "cav-report": report_parser,
        "cav-bag": bag_parser, "cav-scenario": scenario_parser,
    }
    return {name: build() for name, build in builders.items()}


def _walk(parser: argparse.ArgumentParser
          ) -> Iterator[tuple[argparse.ArgumentParser, argparse.Action]]:
    """Every action of a parser and of its subcommands' parsers, with the parser it is in."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield from _walk(sub)
        elif not isinstance(action, argparse._HelpAction):
            yield parser, action


def _forms(default: object) -> set[str]:
    """How a default may be written in a help text."""
    if isinstance(default, list | tuple) and not default:
        return {"none"}
    forms = {str(default)}
    if isinstance(default, int) and not isinstance(default, bool):
        forms.add(f"{default:,}")
    if isinstance(default, float):
        forms.add(f"{default:g}")
    return forms


def test_every_option_has_a_help_line_with_its_default() -> None:
    problems = []
    for parser in _parsers().values():
        for owner, action in _walk(parser):
            where = f"{owner.prog} {'/'.join(action.option_strings) or action.dest}"
            if not action.help or action.help == argparse.SUPPRESS or not action.help.strip():
                problems.append(f"{where}: no help")
                continue
            text = owner._get_formatter()._expand_help(action)
            if re.search(r"\bissues? \d+", text, re.IGNORECASE):
                problems.append(f"{where}: names an issue number: {text!r}")
            default = action.default
            if (not action.option_strings or default is None or default == argparse.SUPPRESS
                    or action.nargs == 0):  # a flag's default is its absence
                continue
            if "default" not in text or not any(f in text for f in _forms(default)):
                problems.append(f"{where}: default {default!r} not in its help {text!r}")
        for owner in {owner for owner, _ in _walk(parser)} | {parser}:
            if owner.description and re.search(r"\bissues? \d+", owner.description, re.I):
                problems.append(f"{owner.prog}: its description names an issue number")
    assert not problems, "\n".join(problems)


def test_the_commands_build_their_parsers_with_build_parser(
    monkeypatch: pytest.MonkeyPatch
) -> None:
    """What the test above walks is what each command parses with."""
    from bags import cli
    from experiments import compare, evaluate, methods
    from sim_bridge import scenario

    built = []
    for module in (cli, compare, evaluate, methods, scenario):
        original = module.build_parser

        def spy(original: Callable[[], argparse.ArgumentParser] = original
                ) -> argparse.ArgumentParser:
            parser = original()
            built.append(parser.prog)
            return parser

        monkeypatch.setattr(module, "build_parser", spy)
    for main in (cli.main, compare.main, evaluate.main, methods.main, scenario.main):
        with pytest.raises(SystemExit):
            main(["--help"])
    assert built == ["cav-bag", "cav-compare", "cav-eval", "cav-report", "cav-scenario"]
