"""Resume continues a run exactly: a run stopped (Ctrl-C in a real process, or a stop at a chosen
episode) and resumed with ``cav-train --resume RUN`` ends with the rows, seeds and weights of the
uninterrupted run; Ctrl-C saves a resumable state instead of printing a traceback."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.torch import load_file

import training.run as run_module
from cav_core.seeds import TRAINING
from training.train import main as train_main

pytestmark = pytest.mark.sumo

VALUE_RUN = ["--steps", "1200", "--workers", "2", "--batch-size", "4", "--eval-every", "10",
             "--eval-episodes", "2",
             "--confirm-episodes", "2", "--seed", "3", "--set", "episode_steps=40"]
PPO_RUN = ["--variant", "mappo", "--steps", "640", "--workers", "2", "--eval-every", "8",
           "--eval-episodes", "2",
           "--confirm-episodes", "2", "--seed", "2", "--set", "episode_steps=40",
           "--learner-set", "rollout_episodes=4", "--learner-set", "minibatch_episodes=2"]


def rows(run: Path) -> list[dict[str, str]]:
    """``metrics.csv`` without ``wall_s``, training rows in order, evaluation rows after them
    (an evaluation's row lands when its collectors finish, so its place among the training
    rows depends on timing; its content does not)."""
    with (run / "metrics.csv").open(newline="") as handle:
        table = [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(handle)]
    return [r for r in table if r["eval_seeds"] == ""] + sorted(
        (r for r in table if r["eval_seeds"] != ""), key=lambda r: int(r["episode"]))


def same_weights(a: Path, b: Path) -> None:
    left, right = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    assert left.keys() == right.keys()
    for key in left:
        assert left[key].equal(right[key]), key


def test_ctrl_c_saves_a_resumable_state_and_the_resumed_run_equals_the_uninterrupted_one(
    tmp_path: Path,
) -> None:
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert train_main([*VALUE_RUN, "--out", str(whole)]) == 0
    reference = rows(whole)
    episodes = [r for r in reference if r["eval_seeds"] == ""]
    assert len(episodes) == 30 and all(TRAINING.contains(int(r["seed"])) for r in episodes)
    assert [r["eval_seeds"] for r in reference if r["eval_seeds"]] == ["1000000-1000001"] * 3

    proc = subprocess.Popen([sys.executable, "-m", "training.train", *VALUE_RUN, "--out",
                             str(cut)], stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        metrics = cut / "metrics.csv"
        while time.monotonic() < deadline:
            if metrics.is_file() and len(metrics.read_text().splitlines()) >= 1 + 12:
                break
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGINT)  # Ctrl-C reaches the trainer ...
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and f"--resume {cut}" in err
    assert (cut / "state" / "state.json").is_file()
    assert len(rows(cut)) < len(reference)

    assert train_main(["--resume", str(cut), "--workers", "1"]) == 0  # fewer collectors: same run
    assert rows(cut) == reference
    same_weights(cut / "checkpoints" / "last", whole / "checkpoints" / "last")
    same_weights(cut / "checkpoints" / "best", whole / "checkpoints" / "best")


def test_a_ppo_run_stopped_after_a_round_resumes_to_the_uninterrupted_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert train_main([*PPO_RUN, "--out", str(whole)]) == 0
    original = run_module.Run.log

    def stop_after_six(self: run_module.Run, row: dict) -> None:
        original(self, row)
        if self.metrics_rows >= 6 and not self.config.resume:
            self.stop.requested = True

    monkeypatch.setattr(run_module.Run, "log", stop_after_six)
    assert train_main([*PPO_RUN, "--out", str(cut)]) == 130
    assert len([r for r in rows(cut) if r["eval_seeds"] == ""]) == 8  # the round it was in
    assert train_main(["--resume", str(cut / "checkpoints" / "last")]) == 0
    assert rows(cut) == rows(whole)
    train_rows = [r for r in rows(whole) if r["eval_seeds"] == ""]
    assert all(r["epsilon"] == "" and r["mean_q"] == "" for r in train_rows)  # PPO's own
    assert all(r["value_mean"] != "" and r["entropy"] != "" for r in train_rows)
    same_weights(cut / "checkpoints" / "last", whole / "checkpoints" / "last")


def test_resume_refuses_what_contradicts_the_run_and_what_is_not_a_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    assert train_main([*PPO_RUN, "--steps", "160", "--out", str(run)]) == 0
    capsys.readouterr()
    # A value method over a PPO run: named, and nothing written.
    before = sorted(p.name for p in run.rglob("*"))
    assert train_main(["--variant", "qmix", "--resume", str(run / "checkpoints" / "last")]) == 2
    err = capsys.readouterr().err
    assert "mappo run" in err and "--variant 'qmix'" in err and "Traceback" not in err
    assert sorted(p.name for p in run.rglob("*")) == before
    # A finished run resumes to itself.
    assert train_main(["--resume", str(run)]) == 0
    # A checkpoint outside a run (the shipped policy) is a warm start, not a resume.
    from cav_nodes.policies import DEFAULT_POLICY_DIR

    assert train_main(["--resume", str(DEFAULT_POLICY_DIR), "--out", str(tmp_path / "x")]) == 2
    assert "--warm-start" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    # A warm start of a value method from the PPO checkpoint's critic is refused by name.
    assert train_main(["--variant", "qmix", "--warm-start", str(run / "checkpoints" / "last"),
                       "--steps", "80", "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "mappo checkpoint" in err and "critic" in err and "mixer of a qmix run" in err
    assert not (tmp_path / "y").exists()
