"""Bad input to the command-line tools: one clear error before anything runs.

For every tool (``cav-launch``, ``cav-node``, ``cav-train``, ``cav-bag``, ``cav-eval``) a bad flag,
file or field must give a non-zero exit, a message naming the flag, file or field, no traceback,
and nothing created that should not be. The in-process entry points are guarded so that a check
that lets bad input through fails the test at once instead of starting processes or a run
(``run_stack``, ``Run``, ``run_episodes`` are replaced by a tripwire). Only the ``cav-node`` tests
start a (single) ROS process, each on a domain id of its own.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bags import cli as bag_cli
from bags.decode import BagError, read_bag_dir, read_bags
from experiments import evaluate as evaluate_module
from msgs_schema.topics import CLOCK_TOPIC, contract_topics
from sim_bridge.bags import TYPESTORE, BagWriter
from tests.ros_helpers import process_group, ros_env, wait_for_line
from training import train as train_module

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "qmix-150"
RECOVER = "cav-bag recover"


def _tripwire(what: str):
    def trip(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"bad input got through: {what} was reached")

    return trip


def _no_traceback(text: str) -> None:
    assert "Traceback" not in text, text


def _copy_checkpoint(dest: Path) -> Path:
    """The shipped checkpoint's two files (the evaluation JSONs are not needed)."""
    dest.mkdir()
    for name in ("meta.json", "model.safetensors"):
        shutil.copy2(SHIPPED / name, dest / name)
    return dest


# ---------------------------------------------------------------------- cav-launch
@pytest.fixture
def launch(monkeypatch, capsys, tmp_path):
    """``cav-launch`` in process; returns (code, stderr). Starting the stack is a failure."""
    from stack import launch as launch_module

    monkeypatch.setattr(launch_module, "run_stack", _tripwire("run_stack (processes)"))
    run_dir = tmp_path / "run"

    def call(*args: str) -> tuple[int, str]:
        code = launch_module.main([*args, "--run-dir", str(run_dir)])
        out, err = capsys.readouterr()
        _no_traceback(out + err)
        assert not run_dir.exists(), "the run folder was created for a refused launch"
        return code, err

    return call


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--deadline", "-1"], "--deadline"),
        (["--deadline", "0"], "--deadline"),
        (["--deadline", "nan"], "--deadline"),
        (["--epsilon", "1.5"], "--epsilon"),
        (["--epsilon", "-0.1"], "--epsilon"),
        (["--episodes", "0"], "--episodes"),
        (["--seed", "-1"], "--seed"),
        (["--network-seed", "-1"], "--network-seed"),
        (["--domain-id", "233"], "--domain-id"),
        (["--domain-id", "-1"], "--domain-id"),
        (["--set", "nosuch=1"], "nosuch"),
        (["--set", "novalue"], "--set"),
        (["--policy", "nosuch"], "nosuch"),
        (["--sample", "--epsilon", "0.1", "--policy", "untrained"], "--sample"),
        (["--sample", "--policy", "accelerate"], "--sample"),
    ],
)
def test_launch_refuses_a_bad_flag(launch, args, named) -> None:
    code, err = launch(*args)
    assert code == 2
    assert named in err
    assert err.startswith("cav-launch: ")


def test_launch_refuses_json_in_a_read_only_folder(launch, tmp_path) -> None:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("this user can write into a 0o500 folder (root)")
        code, err = launch("--json", str(folder / "out.json"))
        assert code == 2
        assert "--json" in err and "not writable" in err
        assert not (folder / "out.json").exists()
    finally:
        folder.chmod(0o700)


def test_launch_refuses_json_under_a_file(launch, tmp_path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    code, err = launch("--json", str(afile / "out.json"))
    assert code == 2
    assert "--json" in err and "not writable" in err
    assert afile.read_text() == "not a folder"


def test_launch_refuses_json_that_is_a_folder(launch, tmp_path) -> None:
    folder = tmp_path / "results"
    folder.mkdir()
    code, err = launch("--json", str(folder))
    assert code == 2
    assert "--json" in err and "folder" in err
    assert folder.is_dir() and not any(folder.iterdir())


def test_launch_refuses_an_existing_record_folder(launch, tmp_path) -> None:
    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "keep.txt").write_text("mine")
    code, err = launch("--record", str(bag))
    assert code == 2
    assert "--record" in err and "exists" in err
    assert [p.name for p in bag.iterdir()] == ["keep.txt"]


def test_launch_refuses_a_record_folder_that_cannot_be_created(launch, tmp_path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, err = launch("--record", str(afile / "bag"))
    assert code == 2
    assert "--record" in err


@pytest.mark.sumo
def test_launch_refuses_a_truncated_checkpoint(launch, tmp_path) -> None:
    ckpt = _copy_checkpoint(tmp_path / "ckpt")
    weights = ckpt / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    code, err = launch("--policy", str(ckpt))
    assert code == 2
    assert "model.safetensors" in err


@pytest.mark.sumo
def test_launch_refuses_a_checkpoint_with_another_obs_dim(launch, tmp_path) -> None:
    ckpt = _copy_checkpoint(tmp_path / "ckpt")
    meta = json.loads((ckpt / "meta.json").read_text())
    meta["agent"]["obs_dim"] = 11
    (ckpt / "meta.json").write_text(json.dumps(meta))
    code, err = launch("--policy", str(ckpt))
    assert code == 2
    assert "obs_dim" in err and "meta.json" in err


@pytest.mark.sumo
def test_launch_refuses_the_shipped_policy_without_the_shield(launch) -> None:
    """The shipped default observes the road side (obs=v2x): refused without one, by name; a
    paper-observation network trained under a road side is refused by its stopping margin."""
    code, err = launch("--policy", "default", "--set", "road_side=none")
    assert code == 2
    assert "cannot run in this scenario" in err and "obs=v2v" in err
    code, err = launch("--policy", str(SHIPPED), "--set", "road_side=none")
    assert code == 2
    assert "stop_margin_m" in err


@pytest.mark.sumo
def test_launch_refused_later_leaves_no_json_folder(launch, tmp_path) -> None:
    ckpt = _copy_checkpoint(tmp_path / "ckpt")
    (ckpt / "model.safetensors").write_bytes(b"")
    code, err = launch("--policy", str(ckpt), "--json", str(tmp_path / "new" / "out.json"))
    assert code == 2
    assert "model.safetensors" in err
    assert not (tmp_path / "new").exists()


# ---------------------------------------------------------------------- cav-node
_DOMAIN_BASE = 150 + (os.getpid() % 7) * 7
"""Domain ids 150..198: one per test below (offsets 0..6), shifted by the process id."""


def _node(domain_offset: int, *params: str) -> tuple[list[str], dict[str, str], int]:
    domain = _DOMAIN_BASE + domain_offset
    argv = [sys.executable, "-m", "cav_nodes.cav_node", "--ros-args"]
    for param in params:
        argv += ["-p", param]
    return argv, ros_env(domain), domain


def _run_node(domain_offset: int, *params: str) -> tuple[int, str]:
    argv, env, _ = _node(domain_offset, *params)
    with process_group(argv, env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                       text=True) as proc:
        out, _ = proc.communicate(timeout=20)
    return proc.returncode, out


@pytest.mark.ros
@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("offset", "param", "named"),
    [
        (0, "slot:=9", "slot"),
        (1, "epsilon:=2.0", "epsilon"),
    ],
)
def test_node_exits_2_on_a_bad_parameter(offset, param, named) -> None:
    code, out = _run_node(offset, param)
    assert code == 2, out
    assert named in out
    _no_traceback(out)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_node_exits_2_on_a_negative_slot() -> None:
    code, out = _run_node(2, "slot:=-1")
    assert code == 2, out
    assert "slot" in out
    _no_traceback(out)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_node_names_slot_when_it_is_not_a_number() -> None:
    code, out = _run_node(3, "slot:=abc")
    assert code == 2, out
    assert "slot" in out
    _no_traceback(out)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_node_exits_2_on_an_integer_epsilon() -> None:
    code, out = _run_node(4, "epsilon:=2")
    assert code == 2, out
    assert "epsilon" in out
    _no_traceback(out)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_node_exits_2_on_a_parameter_that_is_not_yaml() -> None:
    code, out = _run_node(5, "spec_json:={bad")
    assert code == 2, out
    assert "spec_json" in out
    _no_traceback(out)


@pytest.mark.ros
@pytest.mark.timeout(60)
def test_node_alone_says_it_waits_for_a_bridge_on_its_domain() -> None:
    argv, env, domain = _node(6, "slot:=3")
    with process_group(argv, env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                       text=True) as proc:
        lines = wait_for_line(proc.stdout, f"waiting for a bridge on ROS_DOMAIN_ID={domain}",
                              timeout_s=30)
        assert proc.poll() is None
    _no_traceback("".join(lines))
    assert "/cav_3/odom" in lines[-1]


# ---------------------------------------------------------------------- cav-train
@pytest.fixture
def train(monkeypatch, capsys):
    """``cav-train`` in process; returns (code, stderr). Creating the run is a failure."""
    monkeypatch.setattr(train_module, "Run", _tripwire("Run (the run folder)"))

    def call(*args: str) -> tuple[int, str]:
        code = train_module.main(list(args))
        out, err = capsys.readouterr()
        _no_traceback(out + err)
        return code, err

    return call


def test_train_refuses_an_existing_run_folder(train, tmp_path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    content = "episode,env_steps,episode_reward\n1,200,-3.5\n"
    (out / "metrics.csv").write_text(content)
    code, err = train("--out", str(out))
    assert code != 0
    assert "--resume" in err and "--overwrite" in err
    assert (out / "metrics.csv").read_text() == content
    assert [p.name for p in out.iterdir()] == ["metrics.csv"]


def test_train_refuses_an_unknown_set_name(train, tmp_path) -> None:
    out = tmp_path / "run"
    code, err = train("--set", "unknown=1", "--out", str(out))
    assert code != 0
    assert "unknown" in err
    assert not out.exists()


@pytest.mark.sumo
def test_train_refuses_a_corrupt_warm_start_checkpoint(train, tmp_path) -> None:
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "meta.json").write_text("{not json")
    (ckpt / "model.safetensors").write_bytes(b"")
    out = tmp_path / "run"
    code, err = train("--warm-start", str(ckpt), "--out", str(out))
    assert code != 0
    assert "meta.json" in err
    assert not out.exists()


def test_train_refuses_an_empty_bag_folder(train, tmp_path) -> None:
    bags = tmp_path / "bags"
    bags.mkdir()
    out = tmp_path / "run"
    code, err = train("--source", "bags", "--bags", str(bags), "--out", str(out))
    assert code != 0
    assert str(bags) in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--steps", "0"], "--steps"),
        (["--seed", "-1"], "--seed"),
        (["--variant", "nosuch"], "--variant"),
        (["--source", "nosuch"], "--source"),
        (["--source", "bags"], "--bags"),
        (["--epsilon", "1.5"], "--epsilon"),
        (["--weights-every", "0"], "--weights-every"),
        (["--workers", "0"], "--workers"),
        (["--lr", "0"], "--lr"),
    ],
)
def test_train_refuses_a_bad_flag(train, tmp_path, args, named) -> None:
    out = tmp_path / "run"
    code, err = train(*args, "--out", str(out))
    assert code != 0
    assert named in err
    assert not out.exists()


@pytest.mark.sumo
def test_train_refuses_zero_episodes_per_update(train, tmp_path) -> None:
    out = tmp_path / "run"
    code, err = train("--episodes-per-update", "0", "--steps", "1", "--out", str(out))
    assert code != 0
    assert "--episodes-per-update" in err
    assert not out.exists()


@pytest.mark.sumo
def test_train_refuses_zero_eval_episodes(train, tmp_path) -> None:
    out = tmp_path / "run"
    code, err = train("--eval-episodes", "0", "--steps", "1", "--out", str(out))
    assert code != 0
    assert "--eval-episodes" in err
    assert not out.exists()


# ---------------------------------------------------------------------- bags without metadata
def _clock(sec: int) -> bytes:
    types = TYPESTORE.types
    msg = types["rosgraph_msgs/msg/Clock"](
        clock=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=0)
    )
    return TYPESTORE.serialize_cdr(msg, "rosgraph_msgs/msg/Clock")


@pytest.fixture
def killed_bag(tmp_path) -> Path:
    """A folder ``bags/`` holding one bag as a killed recorder leaves it: chunks flushed, no
    summary, no ``metadata.yaml`` (copied while its writer was still open)."""
    live = tmp_path / "live" / "bag-0"
    writer = BagWriter(live, contract_topics(), flush_interval_s=1e9)
    try:
        for k in range(3):
            writer.write(CLOCK_TOPIC, k * 100_000_000, _clock(k))
        writer.flush()
        bag = tmp_path / "bags" / "bag-0"
        shutil.copytree(live, bag)
    finally:
        writer.close()
    assert not (bag / "metadata.yaml").exists()
    assert list(bag.glob("*.mcap"))
    return bag


def test_read_bags_warns_and_skips_a_bag_without_metadata(killed_bag, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="bags.decode")
    assert read_bags(killed_bag.parent) == []
    warnings = [r.getMessage() for r in caplog.records if r.name == "bags.decode"]
    assert any(str(killed_bag) in w and RECOVER in w for w in warnings), warnings


def test_read_bag_dir_skips_a_bag_without_metadata(killed_bag, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="bags.decode")
    assert read_bag_dir(killed_bag.parent) == []
    assert any(str(killed_bag) in r.getMessage() for r in caplog.records)


def test_read_bags_strict_raises_naming_the_bag_and_the_repair(killed_bag) -> None:
    with pytest.raises(BagError) as excinfo:
        read_bags(killed_bag.parent, strict=True)
    assert str(killed_bag) in str(excinfo.value)
    assert RECOVER in str(excinfo.value)


def test_read_bags_refuses_a_missing_folder(tmp_path) -> None:
    with pytest.raises(BagError, match="not a folder of bags"):
        read_bags(tmp_path / "nosuch")


def test_bag_info_points_to_recover(killed_bag, capsys) -> None:
    assert bag_cli.main(["info", str(killed_bag)]) == 1
    out, err = capsys.readouterr()
    _no_traceback(out + err)
    assert str(killed_bag) in err and RECOVER in err


def test_bag_info_on_a_missing_bag_is_an_error(tmp_path, capsys) -> None:
    missing = tmp_path / "nosuch"
    assert bag_cli.main(["info", str(missing)]) == 1
    out, err = capsys.readouterr()
    _no_traceback(out + err)
    assert str(missing) in err


def test_train_strict_stops_at_a_bag_without_metadata(killed_bag, train, tmp_path) -> None:
    out = tmp_path / "run"
    code, err = train("--source", "bags", "--bags", str(killed_bag.parent), "--strict",
                      "--out", str(out))
    assert code != 0
    assert str(killed_bag) in err and RECOVER in err
    assert not out.exists()


def test_train_skips_a_bag_without_metadata_and_finds_nothing(killed_bag, train, tmp_path,
                                                              caplog) -> None:
    caplog.set_level(logging.WARNING, logger="bags.decode")
    out = tmp_path / "run"
    code, err = train("--source", "bags", "--bags", str(killed_bag.parent), "--out", str(out))
    assert code != 0
    assert "no readable episode" in err
    assert any(str(killed_bag) in r.getMessage() for r in caplog.records)
    assert not out.exists()


def test_bag_recover_of_a_missing_bag(tmp_path, capsys) -> None:
    missing = tmp_path / "nosuch"
    assert bag_cli.main(["recover", str(missing)]) == 1
    out, err = capsys.readouterr()
    _no_traceback(out + err)
    assert str(missing) in err and "does not exist" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_bag_recover_of_random_bytes(tmp_path, capsys) -> None:
    bag = tmp_path / "x"
    bag.mkdir()
    (bag / "bag.mcap").write_bytes(os.urandom(4096))
    assert bag_cli.main(["recover", str(bag)]) == 1
    out, err = capsys.readouterr()
    _no_traceback(out + err)
    assert str(bag) in err and "bag.mcap" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]  # no x-recovered, no staging


def test_bag_recover_of_a_folder_without_mcap(tmp_path, capsys) -> None:
    bag = tmp_path / "empty"
    bag.mkdir()
    assert bag_cli.main(["recover", str(bag)]) == 1
    out, err = capsys.readouterr()
    _no_traceback(out + err)
    assert str(bag) in err and ".mcap" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


# ---------------------------------------------------------------------- cav-eval
@pytest.fixture
def evaluate(monkeypatch, capsys):
    """``cav-eval`` in process; returns (code, stderr). Running an episode is a failure."""
    monkeypatch.setattr(evaluate_module, "run_episodes", _tripwire("run_episodes"))

    def call(*args: str) -> tuple[int, str]:
        code = evaluate_module.main(list(args))
        out, err = capsys.readouterr()
        _no_traceback(out + err)
        return code, err

    return call


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--episodes", "0"], "--episodes"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_eval_refuses_a_bad_flag(evaluate, args, named) -> None:
    code, err = evaluate(*args)
    assert code != 0
    assert named in err


@pytest.mark.sumo
def test_eval_refuses_the_shipped_policy_on_a_scenario_it_was_not_trained_for(evaluate) -> None:
    # Without the shield it runs, on request (tests/test_protocols.py); another arm length
    # changes what its observations mean, and it is refused naming the fields.
    code, err = evaluate("--policy", "default", "--set", "arm_length_m=150", "--episodes", "1")
    assert code != 0
    assert "position_scale_m" in err


@pytest.mark.sumo
@pytest.mark.parametrize("flag", ["--json", "--plot"])
def test_eval_refuses_an_output_that_is_a_folder(evaluate, tmp_path, flag) -> None:
    folder = tmp_path / "results"
    folder.mkdir()
    code, err = evaluate("--episodes", "1", flag, str(folder))
    assert code != 0
    assert flag in err
