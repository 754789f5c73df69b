"""etmpc_gym: a Gymnasium testbed for event-triggered robust NMPC on Pinocchio manipulator models.

Importing the package registers the environments (and nothing heavier: Pinocchio and CasADi are imported
when an environment or a controller is built):

- `etmpc_gym/TwoLinkArm-v0`: the paper's 2-link planar arm.
- `etmpc_gym/UR5-v0`, `etmpc_gym/Panda-v0`: 6- and 7-DoF arms.
- `etmpc_gym/Manipulator-v0`: any compatible arm, `gym.make("etmpc_gym/Manipulator-v0", robot="z1")`.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

#: Steps per episode of every registered environment (10 s at the default dt = 0.05 s).
MAX_EPISODE_STEPS = 200

_ENVS = {
    "etmpc_gym/TwoLinkArm-v0": "etmpc_gym.envs.two_link_arm:TwoLinkArmEnv",
    "etmpc_gym/UR5-v0": "etmpc_gym.envs.ur5:UR5Env",
    "etmpc_gym/Panda-v0": "etmpc_gym.envs.panda:PandaEnv",
    "etmpc_gym/Manipulator-v0": "etmpc_gym.envs.manipulator:ManipulatorEnv",
}


def _register_all() -> None:
    for env_id, entry_point in _ENVS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS)


_register_all()

#: The registered environment ids.
ENV_IDS: tuple[str, ...] = tuple(_ENVS)
