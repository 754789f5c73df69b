"""`etmpc train` on the self-triggered ids: options, errors, and one tiny run evaluated on the frontier."""

from __future__ import annotations

import argparse
import json

import pytest

from benchmarks import train_trigger
from benchmarks.train_checks import check_self_options, is_self_triggered


def test_self_triggered_ids_are_recognised():
    assert is_self_triggered("etmpc_gym/TwoLinkArmSelfTrigger-v0")
    assert is_self_triggered("etmpc_gym/UR5ReachSelfTrigger-v0")
    assert not is_self_triggered("etmpc_gym/TwoLinkArmTrigger-v0")
    assert not is_self_triggered("etmpc_gym/TwoLinkArmReachTrigger-v0")


def _args(**kwargs) -> argparse.Namespace:
    defaults = {
        "env": "etmpc_gym/TwoLinkArmSelfTrigger-v0",
        "hold": "open_loop",
        "dual_mode": False,
        "measurement_penalty": None,
        "tightening": None,
    }
    return argparse.Namespace(**{**defaults, **kwargs})


def test_self_options_defaults_and_errors():
    args = _args()
    check_self_options(args, True)
    assert args.measurement_penalty == 0.01 and args.tightening == "feedback"
    with pytest.raises(ValueError, match="--hold feedback and --dual-mode"):
        check_self_options(_args(hold="feedback"), True)
    with pytest.raises(ValueError, match="--hold feedback and --dual-mode"):
        check_self_options(_args(dual_mode=True), True)
    with pytest.raises(ValueError, match="--measurement-penalty must be finite"):
        check_self_options(_args(measurement_penalty=-1.0), True)
    with pytest.raises(ValueError, match="prices the measurements of a self-triggered id"):
        check_self_options(_args(env="etmpc_gym/TwoLinkArmTrigger-v0", measurement_penalty=0.1), False)
    with pytest.raises(ValueError, match="--tightening must be one of"):
        check_self_options(_args(tightening="tube"), True)
    trigger = _args(env="etmpc_gym/TwoLinkArmTrigger-v0")
    check_self_options(trigger, False)
    # the trigger environment's own default, which its evaluation (`compare`) runs too
    assert trigger.tightening == "auto" and trigger.measurement_penalty is None


def test_bad_self_options_exit_before_training(tmp_path):
    argv = ["--env", "etmpc_gym/TwoLinkArmSelfTrigger-v0", "--hold", "feedback", "--out", str(tmp_path)]
    with pytest.raises(ValueError, match="open loop"):
        train_trigger.main(argv)
    with pytest.raises(ValueError, match="self:ball"):
        train_trigger.main([*argv[:2], "--baselines", "every:1", "ball:0", "--out", str(tmp_path)])
    assert not (tmp_path / "training").exists()


def test_train_on_a_self_triggered_id_and_evaluate_it(tmp_path):
    pytest.importorskip("stable_baselines3")
    argv = [
        "--env",
        "etmpc_gym/TwoLinkArmSelfTrigger-v0",
        "--quick",
        "--timesteps",
        "64",
        "--steps",
        "15",
        "--horizon",
        "6",
        "--tightening",
        "lipschitz",
        "--no-progress-bar",
        "--out",
        str(tmp_path),
    ]
    result = train_trigger.main(argv)
    (model,) = result["models"]
    assert model["agent"].startswith("learned:") and "@" not in model["agent"]
    assert 0 <= model["measurements_saved_pct"] <= 100 and model["violations"] >= 0
    assert set(result["baselines"]) == {"every:1", "every:2"}
    assert result["baselines"]["every:1"]["measurements_saved_pct"] == 0
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved["env"] == "etmpc_gym/TwoLinkArmSelfTrigger-v0"
    meta = json.loads((tmp_path / "ppo_p0.001" / "final" / "metadata.json").read_text())
    assert meta["env_id"] == "etmpc_gym/TwoLinkArmSelfTrigger-v0"
