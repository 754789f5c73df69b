from __future__ import annotations

import pytest
from learned_cases import make_config


@pytest.fixture(scope="session")
def ppo_run(tmp_path_factory):
    """One small PPO run (two shares: one in a worker, one in this process; TensorBoard on; two evaluation
    episodes side by side, in the background), trained once for every test that loads it."""
    pytest.importorskip("stable_baselines3")
    from agents.learned import train

    config = make_config("ppo", n_envs=2, n_workers=2, tensorboard=True, n_eval_envs=2, n_eval_episodes=2)
    return train(config, tmp_path_factory.mktemp("ppo"))
