"""The model selection in the background: held-out evaluations in a process of their own, between rollouts.

SB3's `EvalCallback` stops the training at every evaluation while its episodes play. The evaluation
only reads the policy and the normalisation statistics, so `BackgroundEval` instead saves the model as
it is (a candidate for `best/`), sends the evaluator process its weights and statistics, and lets the
training go on; the evaluator plays the same held-out episodes (reseeded to `eval_seed` every time, the
policy deterministic) and the callback collects the result at a later step: `evaluations.npz`, the
`eval/` log entries and `best/` are those that `EvalCallback` writes, and the training is untouched.

The evaluator (`agents.learned.evaluator`) plays only between rollouts, while the training process
learns and its environment workers wait, and after the training: it takes a core that the training
leaves idle, never the rollouts' own.
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing as mp
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from agents.learned.evaluator import evaluator_loop
from agents.learned.storage import METADATA, save_model
from agents.learned.worker import Cloudpickled

__all__ = ["BackgroundEval"]


class BackgroundEval(BaseCallback):
    """`EvalCallback`'s model selection on held-out episodes, played by a background process.

    Every `eval_freq` calls it saves the model under `pending/` and sends its weights and normalisation
    statistics to the evaluator; each result, once in (looked for at every step, and all awaited when
    the training ends), is logged as `EvalCallback` logs it (`evaluations.npz` in `log_path`,
    `eval/mean_reward`, `eval/mean_ep_length`, at the evaluated step) and a better mean reward makes that
    candidate `best_dir` (with `best_mean_reward` in its metadata). The results are those of
    `EvalCallback` with an evaluation environment of `n_eval_envs` copies of `factory`, normalised as the
    training's and reseeded to `eval_seed` before every evaluation.

    Args:
        factory: A picklable factory of one evaluation environment (with SB3's `Monitor`).
        n_eval_envs: Environments playing the episodes side by side (environment `i` from `eval_seed + i`).
        n_eval_episodes: Episodes per evaluation.
        eval_freq: Evaluate every this many calls (vector steps).
        eval_seed: Seed of every evaluation.
        best_dir: Where the best model goes.
        metadata: The metadata saved with the models.
        pending_dir: Where the candidates wait for their results (removed when none waits).
        log_path: The `.npz` file of the results (`None`: none), as `EvalCallback`'s `evaluations.npz`.
        normalize: Whether the training normalises observations (`VecNormalize`).
        torch_threads: Torch's threads in the evaluator (`None`: torch's default).
    """

    def __init__(
        self,
        factory: Callable[[], gym.Env],
        n_eval_envs: int,
        n_eval_episodes: int,
        eval_freq: int,
        eval_seed: int,
        best_dir: Path,
        metadata: dict[str, Any],
        pending_dir: Path,
        log_path: Path | None = None,
        normalize: bool = True,
        torch_threads: int | None = 1,
    ) -> None:
        super().__init__()
        self.eval_freq = eval_freq
        self.best_dir = Path(best_dir)
        self.pending_dir = Path(pending_dir)
        self.metadata = metadata
        self.log_path = log_path
        if log_path is not None:
            Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        self.best_mean_reward = -math.inf
        self.last_mean_reward = -math.inf
        #: Wall seconds that the evaluation cost the training process: the snapshots, during the rollouts
        #: (`seconds_in_rollouts`), and the wait for the last results, after them.
        self.seconds = 0.0
        self.seconds_in_rollouts = 0.0
        self.evaluations_timesteps: list[int] = []
        self.evaluations_results: list[list[float]] = []
        self.evaluations_length: list[list[int]] = []
        self.evaluations_successes: list[list[Any]] = []
        self._pending: list[tuple[int, Path]] = []
        self._constructor: tuple[type, dict[str, Any]] | None = None
        settings = {
            "eval_seed": eval_seed,
            "n_eval_episodes": n_eval_episodes,
            "normalize": normalize,
            "torch_threads": torch_threads,
        }
        method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(method)
        self._remote, work_remote = ctx.Pipe()
        #: Set while the evaluator may run: between rollouts and after the training.
        self.gate = ctx.Event()
        # daemon: a crashed training process does not leave the evaluator behind
        self._process = ctx.Process(
            target=evaluator_loop,
            args=(work_remote, self._remote, Cloudpickled([factory] * n_eval_envs), settings, self.gate),
            daemon=True,
        )
        self._process.start()
        work_remote.close()

    def _on_step(self) -> bool:
        due = self.n_calls % self.eval_freq == 0
        if not (due or (self._pending and self._remote.poll())):
            return True
        start = time.perf_counter()
        if due:
            self._submit()
        while self._pending and self._remote.poll():
            self._collect()
        elapsed = time.perf_counter() - start
        self.seconds += elapsed
        self.seconds_in_rollouts += elapsed
        return True

    def _on_rollout_start(self) -> None:
        self.gate.clear()

    def _on_rollout_end(self) -> None:
        self.gate.set()

    def _on_training_end(self) -> None:
        self.gate.set()
        start = time.perf_counter()
        while self._pending:
            self._collect()
        self.seconds += time.perf_counter() - start

    def _submit(self) -> None:
        """Save the model as a candidate and send the evaluator its weights and statistics."""
        timesteps = int(self.num_timesteps)
        candidate = self.pending_dir / str(timesteps)
        save_model(self.model, candidate, self.metadata)
        normalizer = self.model.get_vec_normalize_env()
        if self._constructor is None:
            policy = self.model.policy
            self._constructor = (type(policy), policy._get_constructor_parameters())
            constructor = self._constructor
        else:
            constructor = None
        obs_rms = normalizer.obs_rms if normalizer is not None else None
        # numpy copies: torch would send its tensors through shared memory, which the training then updates
        weights = {
            key: value.detach().cpu().numpy().copy() for key, value in self.model.policy.state_dict().items()
        }
        self._remote.send(("evaluate", (weights, obs_rms, constructor)))
        self._pending.append((timesteps, candidate))

    def _collect(self) -> None:
        """Receive the oldest evaluation's result; log it; keep its candidate if it is the best so far."""
        try:
            rewards, lengths, successes = self._remote.recv()
        except EOFError:
            raise RuntimeError(
                "the evaluation process ended without an answer (its error is above)"
            ) from None
        timesteps, candidate = self._pending.pop(0)
        self._log(timesteps, rewards, lengths, successes)
        mean_reward = float(np.mean(rewards))
        self.last_mean_reward = mean_reward
        if mean_reward > self.best_mean_reward:
            self.best_mean_reward = mean_reward
            meta = {**self.metadata, "best_mean_reward": mean_reward, "timesteps": timesteps}
            (candidate / METADATA).write_text(json.dumps(meta, indent=2))
            shutil.rmtree(self.best_dir, ignore_errors=True)
            candidate.rename(self.best_dir)
        else:
            shutil.rmtree(candidate, ignore_errors=True)
        if not self._pending:
            shutil.rmtree(self.pending_dir, ignore_errors=True)

    def _log(self, timesteps: int, rewards: list[float], lengths: list[int], successes: list[Any]) -> None:
        """What `EvalCallback` records of one evaluation, at the step it evaluated."""
        if self.log_path is not None:
            self.evaluations_timesteps.append(timesteps)
            self.evaluations_results.append(rewards)
            self.evaluations_length.append(lengths)
            kwargs = {}
            if successes:
                self.evaluations_successes.append(successes)
                kwargs = {"successes": self.evaluations_successes}
            np.savez(
                self.log_path,
                timesteps=self.evaluations_timesteps,
                results=self.evaluations_results,
                ep_lengths=self.evaluations_length,
                **kwargs,
            )
        mean_reward, mean_length = float(np.mean(rewards)), np.mean(lengths)
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", mean_length)
        if successes:
            self.logger.record("eval/success_rate", np.mean(successes))
        self.logger.record("time/total_timesteps", timesteps, exclude="tensorboard")
        self.logger.dump(timesteps)

    def close(self) -> None:
        """Stop the evaluator and remove the candidates not collected."""
        self.gate.set()
        if self._process.is_alive():
            with contextlib.suppress(OSError):  # a broken pipe: the evaluator is ending anyway
                self._remote.send(("close", None))
            self._process.join(timeout=30)
            if self._process.is_alive():
                self._process.terminate()
        self._remote.close()
        shutil.rmtree(self.pending_dir, ignore_errors=True)
