"""Native vector environments: a batch of environments stepped as arrays, one compiled plant call per step.

`gym.make_vec(env_id, num_envs=B, vectorization_mode="vector_entry_point")` builds them for the torque
ids (`etmpc_gym.vector.torque.ManipulatorVectorEnv` and its robot twins), the trigger ids
(`etmpc_gym.vector.trigger.TriggerVectorEnv`) and the goal-conditioned trigger ids
(`etmpc_gym.vector.reach.ReachTriggerVectorEnv`); the self-triggered environments' batches are
`etmpc_gym.vector.self_trigger.SelfTriggerVectorEnv` and `ReachSelfTriggerVectorEnv`. Their rooms:

- `plant`: `BatchPlant`, the CasADi twin's RK4 mapped over the batch, compiled and cached;
- `disturbances`: `BatchDisturbance`, the built-in disturbances drawn for the batch in one operation;
- `base`: Gymnasium's vector conventions (autoreset modes, one generator, masked `info`);
- `hold_arrays`: the trigger environments' hold steps as array operations (`hold_rules`: their rules);
- `solves`: the trigger environments' solves (one warm start per environment, optional solve threads);
- `torque`, `trigger`, `reach` (with the per-environment tasks), `self_trigger`: the environments.

Importing this package imports nothing heavy; its modules import CasADi (the torque environments
themselves do not).
"""
