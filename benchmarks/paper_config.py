"""The parameters of the paper's example (`PaperExample`): the run of `etmpc paper`, and what its video shows.

Kept apart from the runner (`benchmarks.paper_example`) so that what reads the configuration (the video of
`etmpc video`, the benchmarks) needs none of the run's code.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

import etmpc_gym  # noqa: F401  (registers the environments)
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["TIGHTENINGS", "PaperExample"]

#: The example's tightenings: the paper's Lipschitz radii and the self-designing feedback tube (it shows
#: both; `"auto"` would be one of them).
TIGHTENINGS = ("lipschitz", "feedback")


@dataclass(frozen=True)
class PaperExample:
    """The parameters of the example, all in one place.

    Attributes:
        robot: The 2-link planar arm (`etmpc_gym/TwoLinkArm-v0`: the UR5's shoulder-lift and elbow).
        dt: Control period (s).
        horizon: NMPC horizon `N` (steps); `T_p = N dt = 1 s`.
        steps: Length of each run (the paper's figures show about 100 steps).
        sigma: The rule's `sigma` in (0, 1).
        disturbance: Disturbance type: uniform in the Euclidean ball, on the joint velocities.
        disturbance_bound: `gamma_d`, the bound on `||w_k||` (rad/s per step) of the perturbed run.
        constants_region: Where the NMPC's Lipschitz constants (its tightening) are estimated (`"box"`:
            X x U, as the theory asks).
        rule_constants: The rule's constants: `"plan"` (along the current plan, see `docs/theory.md`);
            the perturbed run is repeated with `"box"` (the paper's constants over X x U) for Fig. 3.
        safety_factor: Factor on the sampled Lipschitz estimates.
        max_tightening: Cap of the tightening radii (fraction of the goal's margin to X).
        tightening: The NMPC's tightening (`MPCSettings.tightening`): `"lipschitz"` (the paper's radii
            from `L_fd`, whose robust-feasibility bound is far below any visible disturbance: the
            guarantee is void and its warning silenced) or `"feedback"` (the ancillary-feedback tube,
            designed by the NMPC for the bound; its bound covers the example's disturbance, and a
            disturbance above it warns with `GuaranteeWarning`). The perturbed run is repeated with the
            other one, so the summary shows both: the paper's tightening and the tube.
        seed: Seed of the perturbed run.
        self_ball: The self-triggered rows' ball (`SelfTriggeredMPC(..., ball=)`, in units of the one-step
            tube radius): near the goal the hold lasts while the tube stays in it.
        self_spread: Their `spread`: away from the goal, how far the tube may reach beyond the nominal
            distance to the goal (a share of it).
    """

    robot: str = "two_link"
    dt: float = 0.05
    horizon: int = 20
    steps: int = 150
    sigma: float = 0.5
    disturbance: str = "uniform"
    disturbance_bound: float = 0.01
    constants_region: str = "box"
    rule_constants: str = "plan"
    safety_factor: float = 1.1
    max_tightening: float = 0.5
    tightening: str = "lipschitz"
    seed: int = 0
    self_ball: float = 3.0
    self_spread: float = 0.9

    def __post_init__(self) -> None:
        if self.tightening not in TIGHTENINGS:
            raise ValueError(f"tightening must be one of {TIGHTENINGS}, got {self.tightening!r}")

    def settings(self, tightening: str | None = None) -> MPCSettings:
        """The NMPC settings of the example (with `"feedback"`: the tube designs itself for the bound)."""
        tube = {"tightening": "feedback"} if (tightening or self.tightening) == "feedback" else {}
        return MPCSettings(
            horizon=self.horizon,
            dt=self.dt,
            constants_region=self.constants_region,
            safety_factor=self.safety_factor,
            max_tightening=self.max_tightening,
            **tube,
        )

    def env(
        self,
        perturbed: bool,
        rule_constants: str | None = None,
        tightening: str | None = None,
        **options: Any,
    ) -> gym.Env:
        """The trigger environment of the nominal or the perturbed run (`tightening`: not its own).

        `options` are further arguments of the trigger environment (an agent spec's `env_kwargs`).
        """
        kwargs = {"disturbance": self.disturbance, "disturbance_bound": self.disturbance_bound}
        options = {"rule_constants": rule_constants or self.rule_constants, **options}
        tightening = tightening or self.tightening
        with warnings.catch_warnings():
            if tightening == "lipschitz":
                # The Lipschitz bound is far below any visible disturbance: the NMPC warns, and the
                # summary reports the bound. The feedback tube's warning, if any, is shown.
                warnings.simplefilter("ignore", GuaranteeWarning)
            return gym.make(
                "etmpc_gym/ManipulatorTrigger-v0",
                robot=self.robot,
                dt=self.dt,
                mpc_settings=self.settings(tightening),
                solve_penalty=0.0,
                max_episode_steps=self.steps,
                **options,
                **(kwargs if perturbed else {}),
            )

    def self_env(self, perturbed: bool) -> gym.Env:
        """The self-triggered twin of `env(perturbed)` (the same NMPC; one step is one hold)."""
        kwargs = {"disturbance": self.disturbance, "disturbance_bound": self.disturbance_bound}
        with warnings.catch_warnings():
            if self.tightening == "lipschitz":
                warnings.simplefilter("ignore", GuaranteeWarning)
            return gym.make(
                "etmpc_gym/ManipulatorSelfTrigger-v0",
                robot=self.robot,
                dt=self.dt,
                mpc_settings=self.settings(),
                solve_penalty=0.0,
                episode_steps=self.steps,
                rule_constants=self.rule_constants,
                **(kwargs if perturbed else {}),
            ).unwrapped
