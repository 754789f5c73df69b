"""etmpc_gym: a Gymnasium testbed for event-triggered robust NMPC on Pinocchio manipulator models.

Importing the package registers the environments (and nothing heavier: Pinocchio and CasADi are imported
when an environment or a controller is built):

- `etmpc_gym/TwoLinkArm-v0`: the paper's 2-link planar arm.
- `etmpc_gym/UR5-v0`, `etmpc_gym/Panda-v0`: 6- and 7-DoF arms.
- `etmpc_gym/Manipulator-v0`: any compatible arm, `gym.make("etmpc_gym/Manipulator-v0", robot="z1")`.
- `etmpc_gym/TwoLinkArmTrigger-v0`, `UR5Trigger-v0`, `PandaTrigger-v0`, `ManipulatorTrigger-v0` (`robot=`):
  the recompute-or-hold environments (action 0 hold, 1 recompute) with the robust NMPC inside.
- `etmpc_gym/TwoLinkArmReach-v0`, `UR5Reach-v0`, `PandaReach-v0`, `ManipulatorReach-v0` and their
  `...ReachTrigger-v0` twins: a new start and goal every episode (`etmpc_gym.tasks`), goal switches
  (`goal_period=`, `goal_tolerance=`) and trajectory tracking (`task="track"`).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

#: Steps per episode of every registered environment (10 s at the default dt = 0.05 s).
MAX_EPISODE_STEPS = 200

_TRIGGER = "etmpc_gym.trigger.env:TriggerEnv"
_VECTOR = "etmpc_gym.vector.torque:"
_VECTOR_TRIGGER = "etmpc_gym.vector.trigger:TriggerVectorEnv"
_VECTOR_REACH_TRIGGER = "etmpc_gym.vector.reach:ReachTriggerVectorEnv"
_VECTOR_SELF = "etmpc_gym.vector.self_trigger:SelfTriggerVectorEnv"
_VECTOR_REACH_SELF = "etmpc_gym.vector.self_trigger:ReachSelfTriggerVectorEnv"
_REACH = "etmpc_gym.envs.reach:ReachEnv"
_REACH_TRIGGER = "etmpc_gym.trigger.reach:ReachTriggerEnv"
_SELF = "etmpc_gym.trigger.self_env:SelfTriggerEnv"
_REACH_SELF = "etmpc_gym.trigger.self_env:ReachSelfTriggerEnv"
#: The self-triggered environments count their episode in plant steps themselves (`episode_steps`): a
#: `TimeLimit` would count decisions.
_SELF_ENVS: dict[str, tuple[str, dict]] = {
    "etmpc_gym/TwoLinkArmSelfTrigger-v0": (_SELF, {"robot": "two_link"}),
    "etmpc_gym/UR5SelfTrigger-v0": (_SELF, {"robot": "ur5"}),
    "etmpc_gym/PandaSelfTrigger-v0": (_SELF, {"robot": "panda"}),
    "etmpc_gym/ManipulatorSelfTrigger-v0": (_SELF, {}),
    "etmpc_gym/TwoLinkArmReachSelfTrigger-v0": (_REACH_SELF, {"robot": "two_link"}),
    "etmpc_gym/UR5ReachSelfTrigger-v0": (_REACH_SELF, {"robot": "ur5"}),
    "etmpc_gym/PandaReachSelfTrigger-v0": (_REACH_SELF, {"robot": "panda"}),
    "etmpc_gym/ManipulatorReachSelfTrigger-v0": (_REACH_SELF, {}),
}
_ENVS: dict[str, tuple[str, dict]] = {
    "etmpc_gym/TwoLinkArm-v0": ("etmpc_gym.envs.two_link_arm:TwoLinkArmEnv", {}),
    "etmpc_gym/UR5-v0": ("etmpc_gym.envs.ur5:UR5Env", {}),
    "etmpc_gym/Panda-v0": ("etmpc_gym.envs.panda:PandaEnv", {}),
    "etmpc_gym/Manipulator-v0": ("etmpc_gym.envs.manipulator:ManipulatorEnv", {}),
    "etmpc_gym/TwoLinkArmTrigger-v0": (_TRIGGER, {"robot": "two_link"}),
    "etmpc_gym/UR5Trigger-v0": (_TRIGGER, {"robot": "ur5"}),
    "etmpc_gym/PandaTrigger-v0": (_TRIGGER, {"robot": "panda"}),
    "etmpc_gym/ManipulatorTrigger-v0": (_TRIGGER, {}),
    "etmpc_gym/TwoLinkArmReach-v0": (_REACH, {"robot": "two_link"}),
    "etmpc_gym/UR5Reach-v0": (_REACH, {"robot": "ur5"}),
    "etmpc_gym/PandaReach-v0": (_REACH, {"robot": "panda"}),
    "etmpc_gym/ManipulatorReach-v0": (_REACH, {}),
    "etmpc_gym/TwoLinkArmReachTrigger-v0": (_REACH_TRIGGER, {"robot": "two_link"}),
    "etmpc_gym/UR5ReachTrigger-v0": (_REACH_TRIGGER, {"robot": "ur5"}),
    "etmpc_gym/PandaReachTrigger-v0": (_REACH_TRIGGER, {"robot": "panda"}),
    "etmpc_gym/ManipulatorReachTrigger-v0": (_REACH_TRIGGER, {}),
}


#: The native vector environments (`gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")`,
#: `etmpc_gym.vector`): the batch steps as arrays, its plants in one compiled call.
_VECTOR_ENVS: dict[str, str] = {
    "etmpc_gym/TwoLinkArm-v0": _VECTOR + "TwoLinkArmVectorEnv",
    "etmpc_gym/UR5-v0": _VECTOR + "UR5VectorEnv",
    "etmpc_gym/Panda-v0": _VECTOR + "PandaVectorEnv",
    "etmpc_gym/Manipulator-v0": _VECTOR + "ManipulatorVectorEnv",
    "etmpc_gym/TwoLinkArmTrigger-v0": _VECTOR_TRIGGER,
    "etmpc_gym/UR5Trigger-v0": _VECTOR_TRIGGER,
    "etmpc_gym/PandaTrigger-v0": _VECTOR_TRIGGER,
    "etmpc_gym/ManipulatorTrigger-v0": _VECTOR_TRIGGER,
    "etmpc_gym/TwoLinkArmReachTrigger-v0": _VECTOR_REACH_TRIGGER,
    "etmpc_gym/UR5ReachTrigger-v0": _VECTOR_REACH_TRIGGER,
    "etmpc_gym/PandaReachTrigger-v0": _VECTOR_REACH_TRIGGER,
    "etmpc_gym/ManipulatorReachTrigger-v0": _VECTOR_REACH_TRIGGER,
    # The self-triggered ids' batches (used once their registration below passes `vector_entry_point`).
    "etmpc_gym/TwoLinkArmSelfTrigger-v0": _VECTOR_SELF,
    "etmpc_gym/UR5SelfTrigger-v0": _VECTOR_SELF,
    "etmpc_gym/PandaSelfTrigger-v0": _VECTOR_SELF,
    "etmpc_gym/ManipulatorSelfTrigger-v0": _VECTOR_SELF,
    "etmpc_gym/TwoLinkArmReachSelfTrigger-v0": _VECTOR_REACH_SELF,
    "etmpc_gym/UR5ReachSelfTrigger-v0": _VECTOR_REACH_SELF,
    "etmpc_gym/PandaReachSelfTrigger-v0": _VECTOR_REACH_SELF,
    "etmpc_gym/ManipulatorReachSelfTrigger-v0": _VECTOR_REACH_SELF,
}


def _register_all() -> None:
    for env_id, (entry_point, kwargs) in _ENVS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point=entry_point,
                vector_entry_point=_VECTOR_ENVS.get(env_id),
                max_episode_steps=MAX_EPISODE_STEPS,
                kwargs=kwargs,
            )
    for env_id, (entry_point, kwargs) in _SELF_ENVS.items():
        if env_id not in registry:
            register(
                id=env_id, entry_point=entry_point, vector_entry_point=_VECTOR_ENVS.get(env_id), kwargs=kwargs
            )


_register_all()

#: The registered environment ids.
ENV_IDS: tuple[str, ...] = tuple(_ENVS)
#: The registered self-triggered environment ids.
SELF_TRIGGER_ENV_IDS: tuple[str, ...] = tuple(_SELF_ENVS)
