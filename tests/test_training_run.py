"""Checkpoints and a tiny training run on the real scenario (no ROS)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from cav_core.seeds import CONFIRM_FIRST
from cav_nodes.agent_net import untrained_network
from cav_nodes.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cav_nodes.policies import NetworkPolicy, make_agent_policy
from experiments.evaluate import main as eval_main
from msgs_schema.observation import ObservationNormalisation
from training.train import main as train_main

pytestmark = pytest.mark.sumo
NORM = ObservationNormalisation()


def test_checkpoint_round_trip_and_mismatches(tmp_path) -> None:
    net = untrained_network(5)
    folder = save_checkpoint(tmp_path / "ck", net, None, variant="qmix", steps=7, seed=5,
                             normalisation=NORM)
    loaded = load_checkpoint(folder, NORM)
    for a, b in zip(net.state_dict().values(), loaded.agent.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert loaded.meta["steps"] == 7 and loaded.meta["variant"] == "qmix"
    obs, mask = np.linspace(0, 1, 10, dtype=np.float32), np.ones(7, np.int8)
    a, b = make_agent_policy(str(folder), 2), NetworkPolicy(net, 2)
    a.reset(0)
    b.reset(0)
    from_checkpoint = [a.act(obs, mask, "v/0") for _ in range(5)]
    assert from_checkpoint == [b.act(obs, mask, "v/0") for _ in range(5)]

    with pytest.raises(CheckpointError, match="normalisation"):
        load_checkpoint(folder, ObservationNormalisation(position_scale_m=50.0))
    meta = json.loads((folder / "meta.json").read_text())
    meta["accelerations_mps2"] = [1.0, 0.0, -1.0]
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="action table"):
        load_checkpoint(folder)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        load_checkpoint(tmp_path)


def test_tiny_sim_training_run_writes_a_run_folder_and_a_usable_checkpoint(tmp_path) -> None:
    out = tmp_path / "run"
    code = train_main(["--variant", "qmix", "--source", "sim", "--steps", "2000", "--workers",
                       "2", "--batch-size", "4", "--eval-every", "5", "--eval-episodes", "1",
                       "--confirm-episodes", "2",
                       "--out", str(out), "--seed", "3"])
    assert code == 0
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["variant"] == "qmix" and config["learner"]["td_lambda"] == 0.4
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows) >= 10 and rows[-1]["eval_reward"] != ""
    assert any(r["loss"] not in ("", "nan") for r in rows)
    assert list((out / "tb").iterdir())
    for name in ("best", "last"):
        assert (out / "checkpoints" / name / "model.safetensors").exists()
    # best is the confirmed proposal, or the last networks; a confirmation ran its own seeds
    selection = json.loads((out / "selection.json").read_text())
    confirmation = selection["confirmation"]
    last_index = selection["evaluations"][-1]["index"]
    if confirmation["needed"]:
        assert confirmation["seeds"] == [CONFIRM_FIRST, CONFIRM_FIRST + 1]
        assert len(confirmation["proposed"]["per_episode"]["rewards"]) == 2
        kept = selection["proposed_index"] if confirmation["proposal_dominates"] else last_index
        assert selection["best_index"] == kept
    else:
        assert selection["best_index"] == selection["proposed_index"] == last_index
    best_weights = (out / "checkpoints" / "best" / "model.safetensors").read_bytes()
    chosen = out / "checkpoints" / "evals" / f"{selection['best_index']:03d}"
    assert (chosen / "model.safetensors").read_bytes() == best_weights
    report = tmp_path / "eval.json"
    assert eval_main(["--policy", str(out / "checkpoints" / "best"), "--episodes", "1",
                      "--json", str(report)]) == 0
    assert json.loads(report.read_text())["episodes"][0]["steps"] == 200


def test_cav_node_policy_and_trainer_greedy_pick_the_same_actions(tmp_path) -> None:
    """The node's per-step policy (NetworkPolicy, hidden state per vehicle) and the trainer's
    batched unroll over a whole episode give the same greedy actions for the same inputs."""
    from cav_nodes.policies import TeamPolicy
    from sim_bridge.env import IntersectionEnv
    from training.learner import Learner, LearnerConfig
    from training.replay import collate
    from training.rollout import collect_episode

    folder = save_checkpoint(tmp_path / "ck", untrained_network(11), None, variant="qmix",
                             steps=0, seed=11, normalisation=NORM)
    checkpoint = load_checkpoint(folder, NORM)
    env = IntersectionEnv()
    try:
        team = TeamPolicy([NetworkPolicy(checkpoint.agent, s) for s in range(8)])
        episode = collect_episode(env, team, seed=21)
    finally:
        env.close()
    learner = Learner(LearnerConfig())
    learner.agent.load_state_dict(checkpoint.agent.state_dict())
    batch = collate([episode])
    with torch.no_grad():
        qs = learner.agent_qs(learner.agent, batch)[0, :-1]
    qs = qs.masked_fill(batch.avail[0, :-1] == 0, float("-inf"))
    greedy = qs.argmax(dim=-1).numpy()
    occupied = episode.actions >= 0
    assert occupied.sum() > 500
    assert np.array_equal(greedy[occupied], episode.actions[occupied])


def _loss_at(folder, batch, seed: int, **learner_config) -> float:
    """The TD loss of a checkpoint's networks (targets = the same networks) on ``batch``, or of
    the trainer's initial networks for ``seed`` when ``folder`` is None."""
    from training.learner import Learner, LearnerConfig

    learner = Learner(LearnerConfig(**learner_config), seed=seed)
    if folder is not None:
        checkpoint = load_checkpoint(folder)
        learner.agent.load_state_dict(checkpoint.agent.state_dict())
        assert learner.mixer is not None and checkpoint.mixer_state
        learner.mixer.load_state_dict(checkpoint.mixer_state)
        learner.sync_targets()
    return learner.update(batch)["loss"]  # the loss before its own step


def test_overlapped_loop_lowers_the_loss_on_a_fixed_batch(tmp_path) -> None:
    """Collectors and learner overlapped: the run makes the recipe's updates and its checkpoint
    has a lower TD loss than the initial networks on episodes it never saw. A short horizon
    (gamma 0.5) lets 57 updates fit the values; with the paper's 0.99 the first updates raise the
    loss while the values grow towards returns of hundreds of steps."""
    from cav_nodes.policies import NetworkTeam
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv
    from training.config import TrainConfig
    from training.replay import collate
    from training.rollout import collect_episode
    from training.run import Run
    from training.train import sim_spec, train_sim

    out = tmp_path / "run"
    config = TrainConfig(steps=3000, workers=2, batch_size=4, episodes_per_update=1,
                         eval_every_episodes=30, eval_episodes=2,
                         confirm_episodes=2, out=str(out), seed=4,
                         env={"episode_steps": 50}, learner={"lr": 1e-3, "gamma": 0.5})
    run = Run(config, sim_spec(config), config.env_config)
    try:
        train_sim(run)
    finally:
        run.close()
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    train_rows = [r for r in rows if r["episode_reward"] != ""]
    assert len(train_rows) == 60 and int(train_rows[-1]["env_steps"]) == 3000
    assert int(rows[-1]["updates"]) == 60 - 3  # one per episode once 4 are stored
    evals = [r for r in rows if r["eval_reward"] != ""]
    assert [int(r["episode"]) for r in evals] == [30, 60]
    assert all(float(r["wall_s"]) >= 0 for r in rows)

    env = IntersectionEnv(EnvConfig.from_kwargs(episode_steps=50))
    try:
        team = NetworkTeam(untrained_network(99), 8, epsilon=1.0)
        batch = collate([collect_episode(env, team, 5000 + k) for k in range(4)])
    finally:
        env.close()
    before = _loss_at(None, batch, seed=4, gamma=0.5)
    after = _loss_at(out / "checkpoints" / "last", batch, seed=4, gamma=0.5)
    assert after < 0.8 * before, (before, after)


@pytest.mark.ros
def test_a_checkpoint_of_the_overlapped_loop_drives_the_cav_nodes(tmp_path) -> None:
    """A tiny run with its collectors as separate processes writes a checkpoint that the eight
    CAV node processes load and drive a lockstep episode with, without a fallback step."""
    from tests.ros_helpers import PATIENT, fresh_domain_id, launch_argv, process_group, ros_env

    out = tmp_path / "run"
    assert train_main(["--steps", "300", "--workers", "2", "--batch-size", "2",
                       "--eval-every", "0", "--eval-episodes", "1", "--out", str(out),
                       "--set", "episode_steps=30"]) == 0
    checkpoint = out / "checkpoints" / "best"
    assert json.loads((checkpoint / "meta.json").read_text())["steps"] == 300
    domain = fresh_domain_id()
    report = tmp_path / "drive.json"
    drive = launch_argv(*PATIENT, "--episodes", "1", "--seed", "13", "--policy", str(checkpoint),
                        "--set", "episode_steps=30", "--json", str(report),
                        "--run-dir", str(tmp_path / "stack"), "--domain-id", str(domain))
    with process_group(drive, ros_env(domain)) as proc:
        assert proc.wait(timeout=300) == 0
    episode = json.loads(report.read_text())["episodes"][0]
    assert episode["steps"] == 30 and episode["fallback_steps"] == 0
    assert "checkpoint:" in (tmp_path / "stack" / "logs" / "cav_3.log").read_text()
