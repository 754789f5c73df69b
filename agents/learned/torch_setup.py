"""Torch settings of a training run: unchecked distributions, batched optimiser steps, an early import."""

from __future__ import annotations

import contextlib
import importlib
import threading
from collections.abc import Iterator

import torch
from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["batched_optimizer_steps", "import_in_background", "unchecked_distributions"]


@contextlib.contextmanager
def unchecked_distributions() -> Iterator[None]:
    """Skip the argument checks of `torch.distributions` (restored afterwards).

    The policy builds a distribution at every forward pass and every minibatch, and the checks (that the
    logits are real, that the actions are in the support) cost about a tenth of the rollouts' own time
    and a twentieth of the updates'; they change no number, and a NaN logit still fails, in the sampling.
    """
    previous = torch.distributions.Distribution._validate_args
    torch.distributions.Distribution.set_default_validate_args(False)
    try:
        yield
    finally:
        torch.distributions.Distribution.set_default_validate_args(previous)


def batched_optimizer_steps(model: BaseAlgorithm) -> None:
    """Let `model`'s optimiser update all its parameters with torch's `foreach` kernels.

    On a CPU torch steps Adam (PPO, DQN) and RMSprop (A2C) one parameter tensor after the other by default,
    a dozen small tensors here, each with its own handful of kernel calls (an eighth of a PPO minibatch).
    The `foreach` kernels do each operation for all of them at once, a fifth faster, and give the same
    numbers. A choice made in the policy's `optimizer_kwargs` stays.
    """
    for group in model.policy.optimizer.param_groups:
        if "foreach" in group and group["foreach"] is None:
            group["foreach"] = True


def import_in_background(name: str) -> threading.Thread:
    """Start importing module `name` in a thread; join it before the module is needed.

    The optimiser's first call imports `torch._dynamo`, seconds of Python that this process would otherwise
    spend after the environments are ready; started first, the import runs while this process waits for
    its workers to build their environments. A failed import is left to the module's user, which imports
    it again and raises.
    """

    def load() -> None:
        with contextlib.suppress(Exception):
            importlib.import_module(name)

    thread = threading.Thread(target=load, name=f"import {name}", daemon=True)
    thread.start()
    return thread
