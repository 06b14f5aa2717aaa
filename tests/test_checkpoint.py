"""Checkpoints carry the scenario's spec and refuse, with one named error, what does not fit."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import pytest
import torch

from cav_core.spec import CavSpec
from cav_nodes.agent_net import untrained_network
from cav_nodes.checkpoint import (
    CheckpointError,
    checkpoint_spec,
    load_checkpoint,
    save_checkpoint,
)
from cav_nodes.policies import DEFAULT_POLICY_DIR
from msgs_schema.observation import ObservationNormalisation

SPEC = CavSpec(junction_entry_m=10.4)


def _save(folder: Path, **kwargs) -> Path:
    return save_checkpoint(folder, untrained_network(0), None, variant="qmix", steps=3, seed=0,
                           **kwargs)


def _edit_meta(folder: Path, edit) -> None:
    meta = json.loads((folder / "meta.json").read_text())
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta, indent=1))


def test_round_trip_with_a_spec(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["spec"] == SPEC.as_dict()
    assert meta["obs_normalisation"] == SPEC.normalisation.as_dict()
    loaded = load_checkpoint(folder, spec=SPEC)
    assert loaded.spec == SPEC and checkpoint_spec(loaded.meta) == SPEC
    for a, b in zip(untrained_network(0).state_dict().values(),
                    loaded.agent.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert loaded.mixer_state == {} and not loaded.agent.training
    # the normalisation keyword alone still works and stores no spec
    old = _save(tmp_path / "old", normalisation=ObservationNormalisation())
    assert checkpoint_spec(load_checkpoint(old).meta) is None


def test_save_refuses_a_normalisation_that_contradicts_the_spec(tmp_path) -> None:
    with pytest.raises(ValueError, match="disagrees"):
        _save(tmp_path / "ck", spec=SPEC, normalisation=ObservationNormalisation(50.0))
    with pytest.raises(ValueError, match="spec or its normalisation"):
        _save(tmp_path / "ck")


def test_spec_mismatch_names_every_field_with_both_values(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    unshielded = dataclasses.replace(SPEC, stop_margin_m=None)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(folder, spec=unshielded)
    message = str(err.value)
    assert f"{folder} was trained for stop_margin_m=1.0, the scenario has stop_margin_m=None" \
        in message
    assert "meta.json" in message

    other = dataclasses.replace(SPEC, stop_margin_m=None, position_scale_m=50.0)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(folder, spec=other)
    message = str(err.value)
    assert "stop_margin_m=1.0" in message and "stop_margin_m=None" in message
    assert "position_scale_m=100.0" in message and "position_scale_m=50.0" in message
    assert "junction_entry_m" not in message


def test_truncated_weights_are_one_checkpoint_error_naming_the_file(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    weights = folder / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"model\.safetensors: unreadable \(truncated"):
        load_checkpoint(folder)
    weights.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"model\.safetensors"):
        load_checkpoint(folder, spec=SPEC)


def test_invalid_meta_json_names_the_file(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    (folder / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"ck/meta\.json: not JSON"):
        load_checkpoint(folder)
    (folder / "meta.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match=r"ck/meta\.json: must be a JSON object, got list"):
        load_checkpoint(folder)


def test_missing_files_are_named(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    (folder / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match=r"not a checkpoint .*missing .*model\.safetensors"):
        load_checkpoint(folder)
    with pytest.raises(CheckpointError, match="no such folder"):
        load_checkpoint(tmp_path / "nowhere")


def test_agent_dimensions_off_the_contract_are_refused_at_load(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    _edit_meta(folder, lambda meta: meta["agent"].update(obs_dim=11))
    with pytest.raises(CheckpointError,
                       match=r"agent\.obs_dim=11, the observation layout has 10 entries"):
        load_checkpoint(folder)
    _edit_meta(folder, lambda meta: meta["agent"].update(obs_dim=10, n_actions=5))
    with pytest.raises(CheckpointError,
                       match=r"agent\.n_actions=5, the action table has N_ACTIONS=7"):
        load_checkpoint(folder)


def test_unreadable_stored_spec_names_meta_json_and_the_field(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    _edit_meta(folder, lambda meta: meta["spec"].pop("lookahead_m"))
    with pytest.raises(CheckpointError, match=r"meta\.json: field spec.*missing \['lookahead_m'\]"):
        load_checkpoint(folder)
    _edit_meta(folder, lambda meta: meta["spec"].update(lookahead_m=-1.0))
    with pytest.raises(CheckpointError, match=r"meta\.json: field spec.*lookahead_m=-1.0"):
        load_checkpoint(folder)


def test_weights_that_do_not_fit_the_network_name_the_model_file(tmp_path) -> None:
    folder = _save(tmp_path / "ck", spec=SPEC)
    _edit_meta(folder, lambda meta: meta["agent"].update(hidden_dim=32))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: agent weights do not fit"):
        load_checkpoint(folder)


def test_a_checkpoint_without_spec_falls_back_to_the_normalisation(tmp_path, caplog) -> None:
    folder = _save(tmp_path / "old", normalisation=ObservationNormalisation())
    with caplog.at_level(logging.WARNING, logger="cav_nodes.checkpoint"):
        loaded = load_checkpoint(folder, spec=SPEC)
    assert loaded.spec is None
    assert any("carries no spec" in r.getMessage() and r.levelno == logging.WARNING
               for r in caplog.records)
    with pytest.raises(CheckpointError, match="observation normalisation"):
        load_checkpoint(folder, spec=dataclasses.replace(SPEC, position_scale_m=50.0))


def _default_scenario_spec(**kwargs) -> CavSpec:
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv

    env = IntersectionEnv(EnvConfig.from_kwargs(**kwargs))
    try:
        return env.spec
    finally:
        env.close()


@pytest.mark.sumo
def test_the_shipped_policy_fits_the_default_scenario_and_only_with_the_shield() -> None:
    default = _default_scenario_spec()
    loaded = load_checkpoint(DEFAULT_POLICY_DIR, spec=default)
    assert loaded.spec == default
    with pytest.raises(CheckpointError,
                       match=r"stop_margin_m=1\.0, the scenario has stop_margin_m=None"):
        load_checkpoint(DEFAULT_POLICY_DIR, spec=_default_scenario_spec(road_side="none"))
