"""The one set-up of a run (:mod:`stack.run_setup`) and what ``cav-launch`` says and refuses.

- :func:`~stack.run_setup.set_up_run` gives the configuration and spec each kind of policy runs
  with (a rule, the references, a shipped checkpoint), generates the scenario with the
  configuration's step length, and the four tools that run a policy (``cav-eval``'s ``main``
  and ``evaluate_policy``, ``cav-compare``'s cells, ``cav-launch``) run what it builds;
- ``cav-launch`` refuses training-stream seeds unless ``--training-collection`` says the run
  records training data, which ``cav-round``'s collect step does;
- ``--policy default`` between two shipped densities takes the lower one, and says so;
- every ``cav-launch`` option has a help line showing its default;
- the PettingZoo wrapper's spaces follow the observation mode, and PettingZoo's own API test
  passes in every mode.

No ROS process starts here: the launcher's ``run_stack`` is replaced by a fake or a tripwire.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cav_core.seeds import TRAINING, training_seed
from cav_nodes.checkpoint import read_checkpoint_spec
from cav_nodes.policies import POLICIES_DIR, TeamPolicy, resolve_policy
from experiments import compare as compare_module
from experiments import evaluate as evaluate_module
from sim_bridge.cav_spec import spec_for
from sim_bridge.config import OBS_MODES, EnvConfig
from sim_bridge.scenario import generate
from stack import launch as launch_module
from stack import run_setup
from stack.run_setup import default_choice, set_up_run

CHECKPOINT_150 = POLICIES_DIR / "coordination-150"
PAPER_OBS_150 = POLICIES_DIR / "qmix-150"
"""A network of the paper's observation trained under a road side (the shield-swap cases)."""
CHECKPOINT_300 = POLICIES_DIR / "coordination-300"
SHORT = {"episode_steps": 3, "warmup_steps": 0}
"""Overrides of the few real episodes here: three steps from time 0."""


def _tripwire(*args: object, **kwargs: object) -> None:
    raise AssertionError("a refused launch reached run_stack (processes)")


# ---------------------------------------------------------------------- the set-up itself
@pytest.mark.sumo
@pytest.mark.parametrize(
    ("policy", "expected"),
    [
        ("accelerate", {"cav_driver": "policy"}),
        ("sumo", {"cav_driver": "sumo"}),
        ("signal", {"cav_driver": "sumo", "junction_type": "traffic_light"}),
        ("overpass", {"cav_driver": "policy", "junction_type": "overpass"}),
        (str(CHECKPOINT_150), {"cav_driver": "policy", "obs": "v2x"}),
    ],
)
def test_set_up_run_gives_each_policy_its_config_and_spec(policy: str, expected: dict) -> None:
    """The configuration is the requested one plus exactly the policy's needs (its driver, its
    junction, a checkpoint's observation mode), the spec is that scenario's, and the team is the
    policy's; a shipped checkpoint runs on the very spec it was trained with."""
    overrides = {"episode_steps": 40, "cav_driver": "policy"}  # a --set driver is the policy's
    run = set_up_run(policy, 150.0, overrides, {"episode_steps": 40})
    config = EnvConfig.from_kwargs(density=150.0, episode_steps=40, **expected)
    assert run.config == config
    assert run.policy == policy and run.needs.cav_driver == expected["cav_driver"]
    assert run.files == generate(config.scenario, step_length_s=config.step_length_s)
    assert run.spec == run.load_spec == spec_for(config, run.files)
    assert isinstance(run.team, TeamPolicy) and len(run.team.agents) == config.n_agents
    assert run.team.cav_driver == expected["cav_driver"]
    assert run.choice is None
    if Path(policy).is_dir():
        assert run.spec == read_checkpoint_spec(Path(policy))
        assert run.team.name == f"checkpoint:{policy}"


@pytest.mark.sumo
def test_set_up_run_generates_the_scenario_with_the_step_length() -> None:
    """``--set step_length_s=0.2``: the scenario's files and the spec are those of 0.2 s steps
    (the drift the four copies had: two of them generated every scenario with 0.1 s)."""
    run = set_up_run("keep", 150.0, {"step_length_s": 0.2})
    assert run.config.step_length_s == 0.2 and run.spec.step_length_s == 0.2
    assert run.files == generate(run.config.scenario, step_length_s=0.2)
    assert run.files != generate(run.config.scenario)
    assert "-dt0.2-" in run.files.folder.name


@pytest.mark.sumo
def test_set_up_run_of_default_names_the_checkpoint_and_why() -> None:
    run = set_up_run("default", 225.0, {})
    assert run.policy == str(CHECKPOINT_150) == resolve_policy("default", 225.0)
    assert run.choice == default_choice(225.0)
    assert run.spec == read_checkpoint_spec(CHECKPOINT_150)


@pytest.mark.sumo
def test_set_up_run_swaps_the_shield_for_a_checkpoint_only_through_shield_load_spec(
    capsys,
) -> None:
    """A shielded checkpoint run without the shield: the scenario's spec has no stopping
    margin, the checkpoint is loaded with its own (:func:`shield_load_spec`, the one place that
    decides), and the tool says so unless told to be silent."""
    run = set_up_run(str(PAPER_OBS_150), 150.0, {"road_side": "none"}, prog="cav-test")
    assert run.spec.stop_margin_m is None
    assert run.load_spec.stop_margin_m == read_checkpoint_spec(PAPER_OBS_150).stop_margin_m
    trained = read_checkpoint_spec(PAPER_OBS_150)
    assert run.load_spec == dataclasses.replace(run.spec, stop_margin_m=trained.stop_margin_m,
                                                road_side=trained.road_side)
    assert "cav-test: running" in capsys.readouterr().err
    assert set_up_run(str(PAPER_OBS_150), 150.0, {"road_side": "none"},
                      prog=None).load_spec == run.load_spec
    assert capsys.readouterr().err == ""
    # a checkpoint whose observation carries the road side's decisions has nothing to swap to
    with pytest.raises(ValueError, match=r"cannot run in this scenario.*obs=v2v"):
        set_up_run(str(CHECKPOINT_150), 150.0, {"road_side": "none"}, prog=None)


def test_set_up_run_refuses_a_density_given_twice() -> None:
    with pytest.raises(ValueError, match="density=300"):
        set_up_run("keep", 150.0, {"density": 300})
    with pytest.raises(ValueError, match="density_veh_h_lane=300"):
        set_up_run("keep", 150.0, {"density_veh_h_lane": 300})


# ---------------------------------------------------------------------- the callers use it
@pytest.fixture
def spy(monkeypatch):
    """Replace ``set_up_run`` in a caller's module by a recorder of the real one; returns the
    list of ``(args, kwargs, result)`` of its calls."""
    calls: list[tuple[tuple, dict, run_setup.RunSetup]] = []

    def install(module: Any) -> list[tuple[tuple, dict, run_setup.RunSetup]]:
        def recorder(*args: Any, **kwargs: Any) -> run_setup.RunSetup:
            result = run_setup.set_up_run(*args, **kwargs)
            calls.append((args, kwargs, result))
            return result

        monkeypatch.setattr(module, "set_up_run", recorder)
        return calls

    return install


@pytest.mark.sumo
def test_cav_eval_runs_the_shared_set_up_and_says_which_default(spy, tmp_path, capsys) -> None:
    calls = spy(evaluate_module)
    out = tmp_path / "eval.json"
    assert evaluate_module.main([
        "--policy", "default", "--density", "225", "--episodes", "1", "--seed", "40",
        "--set", "episode_steps=3", "--json", str(out)]) == 0
    ((args, _, run),) = calls
    assert args[:2] == ("default", 225.0)
    report = json.loads(out.read_text())
    assert report["config"] == run.config.as_dict()
    assert report["policy"] == run.team.name == f"checkpoint:{CHECKPOINT_150}"
    err = capsys.readouterr().err
    assert f"cav-eval: {default_choice(225.0)}" in err


@pytest.mark.sumo
def test_evaluate_policy_runs_the_shared_set_up(spy) -> None:
    calls = spy(evaluate_module)
    result = evaluate_module.evaluate_policy("overpass", 300.0, dict(SHORT), 40, 1)
    ((args, _, run),) = calls
    assert args == ("overpass", 300.0, SHORT)
    assert result["config"] == run.config.as_dict()
    assert result["config"]["scenario"]["junction_type"] == "overpass"
    assert len(result["episodes"]) == 1 and result["episodes"][0]["steps"] == 3


@pytest.mark.sumo
def test_compare_cells_run_the_shared_set_up(spy) -> None:
    calls = spy(compare_module)
    config, records = compare_module.run_cell("sumo", 150.0, "cold", {"episode_steps": 3}, 40, 1)
    ((args, _, run),) = calls
    assert args[0] == "sumo" and args[1] == 150.0
    assert args[3] == {"episode_steps": 3}  # what the user asked, checked against the policy
    assert config == run.config.as_dict() and config["cav_driver"] == "sumo"
    assert config["warmup_steps"] == 0  # the protocol's own setting reached the configuration
    assert [r["seed"] for r in records] == [40]


@pytest.fixture
def fake_stack(monkeypatch):
    """``run_stack`` replaced by a recorder of what it was given: no process starts."""
    seen: dict[str, Any] = {}

    def fake(args: argparse.Namespace, run_dir: Path, spec: Any, hold_watchdog: bool = False):
        seen.update(args=args, spec=spec)
        return launch_module.LaunchResult(code=0, results=None)

    monkeypatch.setattr(launch_module, "run_stack", fake)
    return seen


@pytest.mark.sumo
def test_cav_launch_runs_the_shared_set_up_and_says_which_default(
    spy, fake_stack, tmp_path, capsys
) -> None:
    """At 225 veh/h/lane (midway between the shipped 150 and 300) ``--policy default`` is the
    150 policy, and the launcher says which checkpoint and why before it starts anything."""
    calls = spy(launch_module)
    assert launch_module.main(["--policy", "default", "--density", "225", "--set",
                               "warmup_steps=3", "--run-dir", str(tmp_path / "run")]) == 0
    ((args, kwargs, run),) = calls
    assert args[:3] == ("default", 225.0, {"warmup_steps": 3})
    assert kwargs["prog"] is None  # the launcher refuses a swap itself (the nodes could not)
    launched = fake_stack["args"]
    assert fake_stack["spec"] == run.spec
    assert launched.files == run.files
    assert launched.policy == str(CHECKPOINT_150.resolve())
    err = capsys.readouterr().err
    assert f"[launch] {default_choice(225.0)}" in err
    assert "policies/coordination-150" in err and "a tie takes the lower density" in err
    assert "development seeds, not held out" in err


def test_default_choice_says_why() -> None:
    assert resolve_policy("default", 225.0) == str(CHECKPOINT_150)
    assert resolve_policy("default", 226.0) == str(CHECKPOINT_300)
    tie = default_choice(225.0)
    assert tie.startswith("--policy default at 225 veh/h/lane: policies/coordination-150 ")
    assert "300 veh/h/lane is as near, and a tie takes the lower density" in tie
    assert "trained for this density" in default_choice(300.0)
    near = default_choice(280.0)
    assert "policies/coordination-300" in near and "nearest density in defaults.json" in near
    assert "tie" not in near


@pytest.mark.sumo
def test_cav_launch_refuses_a_checkpoint_under_a_swapped_shield(tmp_path, capsys) -> None:
    """What cav-eval allows (:func:`shield_load_spec`) the stack cannot run: its nodes load the
    checkpoint with the scenario's spec. Refused before anything starts, naming the field."""
    code = launch_module.main(["--policy", str(PAPER_OBS_150), "--set", "road_side=none",
                               "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("cav-launch: ") and err.count("\n") == 1
    assert "stop_margin_m" in err and "cav-eval" in err
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------------- training seeds
@pytest.fixture
def refused(monkeypatch, capsys, tmp_path):
    """``cav-launch`` in process where nothing may start or be written: (code, stderr)."""
    monkeypatch.setattr(launch_module, "run_stack", _tripwire)
    cache = tmp_path / "scenarios"
    monkeypatch.setenv("CAV_SCENARIO_CACHE", str(cache))
    run_dir, bag = tmp_path / "run", tmp_path / "bag"

    def call(*args: str) -> tuple[int, str]:
        code = launch_module.main([*args, "--run-dir", str(run_dir), "--record", str(bag)])
        out, err = capsys.readouterr()
        assert "Traceback" not in out + err
        assert not run_dir.exists() and not bag.exists() and not cache.exists()
        return code, err

    return call


@pytest.mark.parametrize("seed", [TRAINING.first, training_seed(0, 0), TRAINING.last])
def test_cav_launch_refuses_training_seeds_of_a_run_that_is_no_collection(refused, seed) -> None:
    code, err = refused("--seed", str(seed), "--policy", "keep")
    assert code == 2
    assert err.startswith("cav-launch: --seed ") and err.count("\n") == 1
    assert "training seeds" in err and "--training-collection" in err


def test_cav_launch_refuses_a_block_of_seeds_that_runs_into_the_training_stream(refused) -> None:
    code, err = refused("--seed", str(TRAINING.first - 2), "--episodes", "3")
    assert code == 2 and err.count("\n") == 1 and "training seeds" in err


@pytest.mark.parametrize("seed", [0, 2_000_000])
def test_a_training_collection_refuses_seeds_off_the_training_stream(refused, seed) -> None:
    code, err = refused("--seed", str(seed), "--training-collection")
    assert code == 2
    assert err.startswith("cav-launch: --seed ") and err.count("\n") == 1
    assert "training collection" in err


def test_a_training_collection_needs_a_recording(monkeypatch, capsys, tmp_path) -> None:
    monkeypatch.setattr(launch_module, "run_stack", _tripwire)
    code = launch_module.main(["--seed", str(training_seed(0, 0)), "--training-collection",
                               "--run-dir", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--record" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.sumo
def test_the_collect_round_launches_a_training_collection_the_launcher_accepts(
    monkeypatch, fake_stack, tmp_path, capsys
) -> None:
    """``cav-round`` records on training seeds and says so (``--training-collection``); the
    launcher takes exactly that command line (and says what its seeds are)."""
    from training import round as round_module

    launched: list[list[str]] = []

    def fake_run(argv: list[str], *args: object, **kwargs: object):
        launched.append(list(argv))
        return subprocess.CompletedProcess(argv, 1)  # a failed collection: no training follows

    with monkeypatch.context() as patch:  # subprocess.run itself: undone before the launch
        patch.setattr(round_module.subprocess, "run", fake_run)
        assert round_module.main(["--bags", str(tmp_path / "bags"), "--out",
                                  str(tmp_path / "out"), "--seed", "5", "--episodes", "2",
                                  "--set", "episode_steps=3"]) == 1
    ((argv,),) = [launched]
    assert argv[1:3] == ["-m", "stack.launch"] and "--training-collection" in argv
    assert argv[argv.index("--seed") + 1] == str(training_seed(5, 0))
    capsys.readouterr()
    assert launch_module.main(argv[3:]) == 0
    assert fake_stack["args"].seed == training_seed(5, 0)
    assert "(training seeds, a training collection)" in capsys.readouterr().err


# ---------------------------------------------------------------------- --help
def test_every_cav_launch_option_has_a_help_line_with_its_default() -> None:
    """Every option says what it does; one that takes a value and has a default shows it (a
    flag's default is off; an empty list shows as ``none``)."""
    parser = launch_module.build_parser()
    formatter = parser._get_formatter()
    options = [a for a in parser._actions if a.option_strings]
    assert len(options) > 25
    for action in options:
        name = action.option_strings[-1]
        assert action.help and action.help != argparse.SUPPRESS, f"{name} has no help"
        text = formatter._expand_help(action)
        if action.nargs == 0 or action.default is None:
            continue
        if action.default == []:
            assert "default: none" in text, f"{name}: {text!r}"
            continue
        shown = {str(action.default)}
        if isinstance(action.default, float):
            shown.add(f"{action.default:g}")
        assert any(s in text for s in shown), f"{name} does not show its default: {text!r}"
    assert "--training-collection" in parser.format_help()


def test_cav_launch_help_names_no_issue_numbers() -> None:
    text = launch_module.build_parser().format_help().lower()
    assert "issue" not in text


# ---------------------------------------------------------------------- PettingZoo
@pytest.mark.sumo
@pytest.mark.parametrize("mode", OBS_MODES)
def test_pettingzoo_api_and_spaces_in_every_observation_mode(mode: str) -> None:
    from pettingzoo.test import parallel_api_test

    from sim_bridge import make_env

    env = make_env(density=300, seed=7, obs=mode, episode_steps=25)
    try:
        dim, n_actions = env.pymarl.spec.obs_dim, env.pymarl.spec.n_actions
        assert dim == env.pymarl.obs_dim == {"paper": 10, "v2x": 49, "v2v": 90}[mode]
        parallel_api_test(env, num_cycles=30)
        obs, _ = env.reset(seed=7)
        rng = np.random.default_rng(0)
        while env.agents:
            for name in env.possible_agents:
                space = env.observation_space(name)
                assert space["observation"].shape == (dim,)
                assert space["action_mask"].shape == (n_actions,)
                assert space.contains(obs[name]), (name, obs[name])
            assert env.state_space.shape == (env.pymarl.n_agents * dim,)
            assert env.state_space.contains(env.state())
            actions = {name: int(rng.choice(np.flatnonzero(obs[name]["action_mask"])))
                       for name in env.agents}
            obs, *_ = env.step(actions)
    finally:
        env.close()
