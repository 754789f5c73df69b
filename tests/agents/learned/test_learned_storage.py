from __future__ import annotations

import shutil

import pytest

pytest.importorskip("stable_baselines3")

from agents.learned import load_metadata, resolve_model


def test_a_run_resolves_to_its_best_model_and_a_folder_to_its_own(ppo_run) -> None:
    model, meta, stats = resolve_model(ppo_run.out)
    assert model == ppo_run.best / "model.zip" and meta == ppo_run.best / "metadata.json"
    assert stats == ppo_run.best / "vecnormalize.pkl"
    assert resolve_model(ppo_run.final)[0] == ppo_run.final / "model.zip"
    assert resolve_model(ppo_run.final / "model")[0] == ppo_run.final / "model.zip"  # the suffix is optional


def test_the_metadata_is_json_of_every_setting(ppo_run) -> None:
    meta = load_metadata(ppo_run.final)
    settings = meta["env_kwargs"]["mpc_settings"]
    assert settings["type"] == "MPCSettings" and settings["horizon"] == 15 and settings["robust"] is False
    assert meta["features"] == {"floor": 1e-6, "ratio_clip": 40.0, "ratios": True}
    assert meta["timesteps"] >= 256 and meta["hyperparameters"]["n_steps"] == 64


def test_missing_model_or_metadata_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no model.zip"):
        resolve_model(tmp_path)
    with pytest.raises(FileNotFoundError, match="no model at"):
        resolve_model(tmp_path / "nothing.zip")
    (tmp_path / "model.zip").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="no metadata.json"):
        resolve_model(tmp_path)


def test_a_model_set_resolves_to_the_robots_model_and_names_the_ones_it_has(ppo_run, tmp_path) -> None:
    shutil.copytree(ppo_run.out, tmp_path / "two_link")
    (tmp_path / "notes").mkdir()  # a folder without a model is not a member
    model, meta, _ = resolve_model(tmp_path, "two_link")
    assert model == tmp_path / "two_link" / "best" / "model.zip"
    assert load_metadata(tmp_path, "two_link")["robot"] == "two_link"
    with pytest.raises(ValueError, match=r"no model for robot 'ur5'; it has two_link"):
        resolve_model(tmp_path, "ur5")
    with pytest.raises(ValueError, match="model set .*say which robot"):
        resolve_model(tmp_path)
    assert resolve_model(ppo_run.out, "ur5")[0] == ppo_run.best / "model.zip"  # a single model: as it is
