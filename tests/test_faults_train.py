"""Faults a new user hit in the trainer, the experiments and the benchmarks: each gives a clear
error naming what is wrong, before anything is created, and no traceback."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from bench.cli import main as bench_main
from cav_core.seeds import TRAINING
from experiments.compare import main as compare_main
from experiments.evaluate import main as eval_main
from experiments.methods import main as report_main
from training.collect import check_ray_address
from training.train import main as train_main


def _closed_port() -> int:
    """A local TCP port nothing listens on (bound, then released)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_an_unreachable_ray_head_is_named_before_anything_is_created(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    address = f"127.0.0.1:{_closed_port()}"
    out = tmp_path / "run"
    started = time.monotonic()
    assert train_main(["--ray", address, "--steps", "200", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--ray {address}" in err and "cannot be reached" in err and "Traceback" not in err
    assert not out.exists()
    report = tmp_path / "eval.json"
    assert eval_main(["--policy", "accelerate", "--ray", address, "--episodes", "1",
                      "--json", str(report)]) == 2
    assert f"--ray {address}" in capsys.readouterr().err and not report.exists()
    assert time.monotonic() - started < 120  # refused, not waited out (Ray's connect: minutes)
    with pytest.raises(ValueError, match="HEAD:PORT"):
        check_ray_address("no-port-here")
    check_ray_address("")  # a local instance and auto pass without a probe
    check_ray_address("auto")


def test_cav_eval_refuses_a_file_as_sumo_output_and_training_seeds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    afile = tmp_path / "a-file"
    afile.write_text("x")
    assert eval_main(["--policy", "accelerate", "--episodes", "1", "--sumo-output",
                      str(afile)]) == 2
    err = capsys.readouterr().err
    assert "--sumo-output" in err and "a file" in err and "Traceback" not in err
    assert eval_main(["--policy", "accelerate", "--episodes", "2",
                      "--seed", str(TRAINING.first)]) == 2
    assert "training seeds" in capsys.readouterr().err


def test_benchmark_and_table_flags_are_checked_and_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as stop:
        bench_main(["env", "--episodes", "0"])
    assert stop.value.code == 2 and "--episodes 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench_main(["ros", "--repeats", "0"])
    assert "--repeats 0" in capsys.readouterr().err
    assert compare_main(["--densities", "abc", "--out", str(tmp_path / "c")]) == 2
    assert "--densities 'abc': 'abc' is not a number" in capsys.readouterr().err
    impairment = ["impairment", "--out", str(tmp_path / "imp")]
    assert report_main([*impairment, "--delays", "abc"]) == 2
    assert "--delays 'abc'" in capsys.readouterr().err
    assert report_main([*impairment, "--losses", "0,1.5"]) == 2
    assert "--losses '0,1.5': 1.5 is above 1" in capsys.readouterr().err
    assert report_main([*impairment, "--delays", "0,-5"]) == 2
    assert "--delays '0,-5': -5 is below 0" in capsys.readouterr().err
    assert not (tmp_path / "imp").exists() and not (tmp_path / "c").exists()
