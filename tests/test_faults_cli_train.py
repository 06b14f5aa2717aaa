"""Faults a new user hit with ``cav-train``, ``cav-round`` and ``cav-bench``: each is refused with
one clear line on stderr and exit status 2, before anything is written (no run folder, no
``config.json``, ``metrics.csv`` or ``tb/``); and every option's help names its default."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from bench.cli import build_parser as bench_parser
from bench.cli import main as bench_main
from experiments.evaluate import main as eval_main
from training import collect
from training.collect import check_ray_address
from training.config import (
    LEARNER_RULES,
    TrainConfig,
    build_parser,
    check_learner_settings,
    flag_of,
    parse_args,
)
from training.learner import LearnerConfig
from training.ppo import PPOConfig
from training.registry import METHOD_NAMES, method
from training.round import build_parser as round_parser
from training.round import main as round_main
from training.train import main as train_main

needs_no_cuda = pytest.mark.skipif(torch.cuda.is_available(),
                                   reason="checks a machine without CUDA")
TINY = ["--steps", "200", "--workers", "1", "--batch-size", "2", "--eval-episodes", "1",
        "--confirm-episodes", "2"]


def _one_error_line(err: str, prog: str) -> str:
    """The one ``prog: ...`` line of ``err`` (and no traceback)."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith(f"{prog}: ")]
    assert len(lines) == 1, err
    return lines[0]


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


# ---------------------------------------------------------------------- 1. --device cuda
@needs_no_cuda
def test_cuda_without_a_gpu_is_refused_before_anything_is_created(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert train_main(["--device", "cuda", *TINY, "--out", str(out)]) == 2
    line = _one_error_line(capsys.readouterr().err, "cav-train")
    assert "--device cuda" in line and "no CUDA device" in line
    assert not out.exists()
    keep = tmp_path / "kept"
    assert bench_main(["train", "--device", "cuda", "--steps", "200", "--keep", str(keep)]) == 2
    line = _one_error_line(capsys.readouterr().err, "cav-bench")
    assert "--device cuda" in line and not keep.exists()


# ---------------------------------------------------------------------- 2. --out
def test_an_out_folder_that_cannot_be_made_is_refused_like_cav_eval_refuses_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "a-file"
    afile.write_text("x")
    for out, words in ((Path("/proc/cav-train-run"), "kernel's proc filesystem"),
                       (afile / "run", "is not a folder"),
                       (afile, "is a file")):
        assert train_main([*TINY, "--out", str(out)]) == 2
        line = _one_error_line(capsys.readouterr().err, "cav-train")
        assert f"--out {out}" in line and words in line, line
        assert not out.exists() or out == afile
    assert afile.read_text() == "x"
    # cav-round checks its folders before its collection (minutes) starts.
    bags = tmp_path / "bags"
    assert round_main(["--bags", str(afile / "bags"), "--out", str(tmp_path / "r")]) == 2
    assert "--bags" in _one_error_line(capsys.readouterr().err, "cav-round")
    assert round_main(["--bags", str(bags), "--out", "/proc/cav-round-run"]) == 2
    assert "--out /proc/cav-round-run" in _one_error_line(capsys.readouterr().err, "cav-round")
    assert not bags.exists() and not (tmp_path / "r").exists()
    assert bench_main(["train", "--device", "cpu", "--keep", str(afile / "k")]) == 2
    assert "--keep" in _one_error_line(capsys.readouterr().err, "cav-bench")


# ---------------------------------------------------------------------- 3. --learner-set
BAD_SETTINGS: dict[str, list[str]] = {
    "mixer": ["sum", "5"],
    "optimiser": ["sgd"],
    "init": ["xavier", "null"],
    "target": ["td"],
    "gamma": ["abc", "1.5", "-0.1", "true"],
    "td_lambda": ["abc", "5", "-1", "NaN"],
    "reward_clip": ["5", "[1]", "[10,-5]", '["a",1]', "[0,Infinity]"],
    "lr": ["0", "-1", "abc", "1e999"],
    "lr_decay": ["0", "1.5", "x"],
    "lr_decay_period": ["0", "2.5", "true"],
    "target_update_period": ["0", '"10"'],
    "target_tau": ["-0.1", "1.5", "abc"],
    "grad_clip": ["0", "-1", "Infinity"],
    "mixer_embed_dim": ["0", "32.0"],
    "critic": ["global", "1"],
    "gae_lambda": ["1.1", "abc"],
    "clip": ["0", "1", "abc"],
    "value_clip": ["-0.1", "abc"],
    "epochs": ["0", "1.5"],
    "minibatch_episodes": ["0"],
    "rollout_episodes": ["2.5", "-3"],
    "anneal_lr": ["1", "yes"],
    "total_rollouts": ["0"],
    "entropy_coef": ["-1", "abc"],
    "value_coef": ["abc", "-0.5"],
    "critic_hidden": ["0", "true"],
    "critic_layers": ["-2"],
    "normalise_advantages": ["0"],
    "value_norm": ['"true"'],
}
"""Bad values (as typed after ``NAME=``) of every field of both learner configs."""
VALUE_FIELDS = {f.name for f in dataclasses.fields(LearnerConfig)} - {"variant"}
POLICY_FIELDS = {f.name for f in dataclasses.fields(PPOConfig)} - {"variant"}


def _cases() -> Iterator[tuple[str, str, str]]:
    for name, values in BAD_SETTINGS.items():
        for variant in ("qmix", "mappo"):
            if name in (VALUE_FIELDS if variant == "qmix" else POLICY_FIELDS):
                for value in values:
                    yield variant, name, value


def test_every_learner_field_has_a_rule_and_bad_values_in_this_test() -> None:
    assert set(LEARNER_RULES) == VALUE_FIELDS | POLICY_FIELDS
    assert set(BAD_SETTINGS) == VALUE_FIELDS | POLICY_FIELDS


def test_every_methods_own_recipe_passes_the_rules() -> None:
    for name in METHOD_NAMES:
        config = method(name).config().as_dict()
        config.pop("variant")
        check_learner_settings(name, {k: tuple(v) if isinstance(v, list) else v
                                      for k, v in config.items()})
    # Good values as typed on the command line, JSON read.
    good = parse_args(["--learner-set", "reward_clip=[-1,2]", "--learner-set", "td_lambda=1",
                       "--learner-set", "gamma=0", "--learner-set", "lr_decay=1"])
    assert good.learner == {"reward_clip": (-1, 2), "td_lambda": 1, "gamma": 0, "lr_decay": 1}
    assert parse_args(["--learner-set", "reward_clip=null"]).learner == {"reward_clip": None}
    assert parse_args(["--variant", "mappo", "--learner-set", "anneal_lr=false",
                       "--learner-set", "value_clip=0"]).learner["value_clip"] == 0


@pytest.mark.parametrize(("variant", "name", "value"), list(_cases()))
def test_a_bad_learner_setting_is_refused_when_the_config_is_built(
    variant: str, name: str, value: str
) -> None:
    with pytest.raises(ValueError, match="must be") as refused:
        parse_args(["--variant", variant, "--learner-set", f"{name}={value}"])
    assert f"{name}=" in str(refused.value) or f"--{name} " in str(refused.value)


def test_a_bad_learner_setting_stops_cav_train_before_its_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    for value in ("abc", "5"):
        assert train_main([*TINY, "--learner-set", f"td_lambda={value}", "--out", str(out)]) == 2
        line = _one_error_line(capsys.readouterr().err, "cav-train")
        assert f"--learner-set td_lambda={value!r}" in line or f"td_lambda={value}" in line
        assert "[0, 1]" in line and not out.exists()


# ---------------------------------------------------------------------- 4. --ray
@contextlib.contextmanager
def _http_server(folder: Path) -> Iterator[str]:
    """``python -m http.server`` on a free local port: something that answers, but not Ray."""
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind",
                               "127.0.0.1"], cwd=folder, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert server.poll() is None and time.monotonic() < deadline, "no http.server"
                time.sleep(0.1)
        yield f"127.0.0.1:{port}"
    finally:
        server.kill()
        server.wait()


def _nothing_written(out: Path) -> None:
    assert not out.exists(), sorted(p.name for p in out.iterdir())


@pytest.mark.timeout(120)
def test_an_http_server_at_the_ray_address_is_refused_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    served = tmp_path / "served"
    served.mkdir()
    out = tmp_path / "run"
    with _http_server(served) as address:
        started = time.monotonic()
        assert train_main([*TINY, "--ray", address, "--out", str(out)]) == 2
        line = _one_error_line(capsys.readouterr().err, "cav-train")
        assert f"--ray {address}" in line and "not a Ray head" in line and "HTTP/1" in line
        _nothing_written(out)
        report = tmp_path / "eval.json"
        assert eval_main(["--policy", "accelerate", "--ray", address, "--episodes", "1",
                          "--json", str(report)]) == 2
        assert f"--ray {address}" in _one_error_line(capsys.readouterr().err, "cav-eval")
        assert not report.exists()
        assert bench_main(["collect", "--ray", address]) == 2
        assert f"--ray {address}" in _one_error_line(capsys.readouterr().err, "cav-bench")
        assert time.monotonic() - started < 30  # detected, not waited out


@pytest.mark.timeout(120)
def test_a_silent_listener_is_given_up_on_after_the_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(collect, "RAY_CONNECT_TIMEOUT_S", 1.0)
    out = tmp_path / "run"
    with socket.socket() as listener:  # accepts connections (the backlog), never answers
        listener.bind(("127.0.0.1", 0))
        listener.listen(8)
        address = f"127.0.0.1:{listener.getsockname()[1]}"
        started = time.monotonic()
        assert train_main([*TINY, "--ray", address, "--out", str(out)]) == 2
        elapsed = time.monotonic() - started
    line = _one_error_line(capsys.readouterr().err, "cav-train")
    assert f"--ray {address}" in line and "within 1 s" in line
    assert 0.9 < elapsed < 20
    _nothing_written(out)
    assert collect.RAY_CONNECT_TIMEOUT_S == 1.0  # the bound the test set was the one used


@pytest.mark.timeout(180)
def test_ray_auto_without_a_cluster_is_refused_before_anything_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    pytest.importorskip("ray")
    from ray._private.services import find_gcs_addresses

    if find_gcs_addresses():
        pytest.skip("a Ray instance runs on this machine: auto would find it")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path / "ray-tmp"))  # no stale cluster file
    monkeypatch.setattr(collect, "RAY_CONNECT_TIMEOUT_S", 60.0)
    out = tmp_path / "run"
    assert train_main([*TINY, "--ray", "auto", "--out", str(out)]) == 2
    line = _one_error_line(capsys.readouterr().err, "cav-train")
    assert "--ray auto" in line and "Ray" in line
    _nothing_written(out)


@pytest.mark.timeout(300)
def test_a_real_ray_head_passes_the_checks() -> None:
    """The probe refuses what is not Ray, and only that: a real head's GCS passes it."""
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("Ray is initialised in this process already")
    ray.init(num_cpus=1, include_dashboard=False, object_store_memory=80 * 1024 * 1024)
    try:
        gcs = ray.get_runtime_context().gcs_address
        check_ray_address(gcs, timeout_s=10.0)
        collect._probe_ray(gcs, 60.0)
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------- 5. help texts
def _walk(parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.Action, str]]:
    """``(prog, option, its expanded help)`` of every option of ``parser`` and its subparsers."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _walk(sub)
        elif action.option_strings and not isinstance(action, argparse._HelpAction):
            help_text = (parser._get_formatter()._expand_help(action)
                         if action.help not in (None, argparse.SUPPRESS) else "")
            yield parser.prog, action, help_text


@pytest.mark.parametrize("make", [build_parser, round_parser, bench_parser],
                         ids=["cav-train", "cav-round", "cav-bench"])
def test_every_option_has_a_help_line_naming_its_default(make) -> None:
    options = list(_walk(make()))
    assert options
    for prog, action, help_text in options:
        flag = action.option_strings[-1]
        assert help_text.strip(), f"{prog} {flag} has no help"
        default = action.default
        if default is None or default is argparse.SUPPRESS:
            continue
        if default in ([], (), ""):
            assert "default" in help_text, f"{prog} {flag}: {help_text!r}"
        else:
            assert f"default: {default}" in help_text or f"default: {default!r}" in help_text, (
                f"{prog} {flag}: {help_text!r}")
    prog_help = make().format_help()  # the whole page formats (no stray % in a help text)
    assert "usage:" in prog_help


def test_cav_trains_help_names_each_fields_default() -> None:
    """cav-train's parser SUPPRESSes argparse defaults (the dataclass holds them): its help
    texts name the dataclass's."""
    helps = {a.dest: h for _, a, h in _walk(build_parser())}
    for f in dataclasses.fields(TrainConfig):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
        if default in (None, "", {}):
            continue
        assert f"(default: {default!r})" in helps[f.name], f"{flag_of(f.name)}: {helps[f.name]}"
