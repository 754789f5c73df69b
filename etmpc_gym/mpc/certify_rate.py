"""A proven upper bound of the feedback tube's contraction rate and input spread (branch and bound).

The tube (`etmpc_gym.mpc.tube`) needs, over the design region `X_R x U_R` and the tube `||e||_P <= r`,

    rho  >=  g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2,   J = dF/dx + dF/du K(z, v) at (z + e, v + K e),
    s_i  >=  ||K_i(z, v) P^-1/2||                                              (joint i's input spread).

`certify_rate` proves both over the whole region:

- **Enclosure on a cell** (`etmpc_gym.mpc.certify_cell.CellEnclosure`): on a cell of `X_R x U_R`, the
  tube's deviations entering as the box around the ellipsoid, second-order (`order=2`,
  `etmpc_gym.mpc.certify_taylor`) or third-order (`order=3`, `etmpc_gym.mpc.certify_taylor3`) Taylor
  models of every entry of `G = P^1/2 J P^-1/2` and of `K P^-1/2`, in a well-conditioned form of the
  closed loop, give proven bounds of `||G||` and of each row's norm of `K P^-1/2` over the cell.
- **Branch and bound.** A cell whose bounds are at most the targets is closed; a cell whose centre
  already exceeds a target disproves it; any other is halved along the coordinate of the largest
  weighted width (the weights measured once on the root cell: each coordinate's own excess to the power
  `1 / (order + 1)`, the remainder being of order `order + 1`; or given, `split_weights`). The closed
  cells tile the region (each split replaces a cell by its two halves), so when the queue empties the
  largest closed bound is a bound of the supremum over the whole region.
- **Several runs.** With a `checkpoint` file the state of the branch and bound survives the end of a
  call (a budget), and the next call with the same arguments continues it; `workers` processes share
  each batch of cells.

What the certificate rests on: the RK4 map `F` as the CasADi SX graph the design uses (the same
arithmetic the controller predicts with), the metric and target of the design, the region's boxes, and
IEEE float64 arithmetic with numpy's libm for `sin` and `cos` (covered by the relative slack of the Taylor
models).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.ancillary import AncillaryFeedback
from etmpc_gym.mpc.certify_cell import CellEnclosure
from etmpc_gym.mpc.certify_search import Checkpoint, Evaluator, RateCertificate, branch_and_bound

__all__ = [
    "CERTIFICATE_FORMAT",
    "MARGIN_STEPS",
    "RateCertificate",
    "cached_certificate",
    "certified_ancillary",
    "certify_rate",
    "proven_disturbance",
]

_log = logging.getLogger(__name__)
#: Version of the method and of the cached record; part of the cache key.
CERTIFICATE_FORMAT = "etmpc_gym.certificate/1"


def certify_rate(
    F: ca.Function,
    anc: AncillaryFeedback,
    *,
    target: float | None = None,
    spread_target: np.ndarray | None = None,
    tube_radius: float | None = None,
    max_cells: int = 400_000,
    max_seconds: float = 900.0,
    batch: int = 256,
    order: int = 2,
    workers: int = 1,
    split_weights: np.ndarray | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_seconds: float = 300.0,
) -> RateCertificate:
    """Prove `sup g <= target` and `sup ||K_i P^-1/2|| <= spread_target_i` over the design's region.

    Args:
        F: The RK4 map of the design.
        anc: The design: its metric `P`, target `A*` and regions `X_R`, `U_R`.
        target: The rate to prove (default `anc.rho`), in `(0, inf)`.
        spread_target: The spreads to prove (default `anc.input_spread` raised by 5 %).
        tube_radius: The tube's `P`-norm radius (default `anc.tube_radius`).
        max_cells: Budget of cells evaluated.
        max_seconds: Budget of time (checked between batches).
        batch: Cells evaluated at once.
        order: The Taylor models' order, 2 or 3 (`etmpc_gym.mpc.certify_cell.CellEnclosure`).
        workers: Processes that evaluate each batch (its cells shared out between them; 1: this one).
        split_weights: The weights of the split, one per coordinate (`z`, then `v`), `> 0`: a cell is
            halved along its largest weighted width in the region's unit coordinates. Default: measured
            on the root cell (the module docstring).
        checkpoint: A file (`.npz`) that keeps the branch and bound's state (its open and closed cells,
            bounds and counts): written every `checkpoint_seconds` and when a budget runs out, read when
            the call starts, so that a certificate too long for one run is finished by several calls
            with the same arguments (the budgets are per call; `seconds` and `evaluated` add up). A file
            of another certificate (another map, design, target, tube, order or split) is refused. It
            is removed once the certificate closes or is disproved.
        checkpoint_seconds: Seconds between the checkpoint's writes (> 0).

    Returns:
        The `RateCertificate` (`certified=False` with the reason when a centre exceeds a target or a
        budget runs out).

    Raises:
        ValueError: On a design without a state region, invalid targets or budgets, or a checkpoint of
            another certificate.
    """
    start = time.perf_counter()
    if anc.x_lo is None or anc.x_hi is None:
        raise ValueError("anc must carry its state region X_R (x_lo, x_hi)")
    nu = F.size1_in(1)
    target = float(anc.rho if target is None else target)
    if not (math.isfinite(target) and target > 0):
        raise ValueError(f"target must be finite and > 0, got {target!r}")
    spread_t = anc.input_spread * 1.05 if spread_target is None else np.asarray(spread_target, dtype=float)
    spread_t = np.broadcast_to(spread_t, (nu,)).astype(float)
    if not np.all(np.isfinite(spread_t) & (spread_t > 0)):
        raise ValueError(f"spread_target must be finite and > 0 per joint, got {spread_target!r}")
    radius = float(anc.tube_radius if tube_radius is None else tube_radius)
    if not (math.isfinite(radius) and radius >= 0):
        raise ValueError(f"tube_radius must be finite and >= 0, got {tube_radius!r}")
    for name, value in (("max_cells", max_cells), ("batch", batch), ("workers", workers)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    enclosure = CellEnclosure(F, anc, radius, order=order)
    d = enclosure.dimension
    if split_weights is not None:
        split_weights = np.asarray(split_weights, dtype=float)
        if split_weights.shape != (d,) or not np.all(np.isfinite(split_weights) & (split_weights > 0)):
            raise ValueError(f"split_weights must be {d} finite numbers > 0, got {split_weights!r}")
    store = None
    if checkpoint is not None:
        if not (math.isfinite(checkpoint_seconds) and checkpoint_seconds > 0):
            raise ValueError(f"checkpoint_seconds must be finite and > 0, got {checkpoint_seconds!r}")
        from etmpc_gym.cache_keys import content_key

        key = {
            "F": F.serialize().encode(),
            "P": anc.P,
            "A_star": anc.A_star,
            "region": [anc.x_lo, anc.x_hi, anc.u_lo, anc.u_hi],
            "target": target,
            "spread_target": spread_t,
            "radius": radius,
            "order": order,
            "split_weights": split_weights,
        }
        store = Checkpoint(Path(checkpoint), content_key(CERTIFICATE_FORMAT, key), checkpoint_seconds)
    with Evaluator(enclosure, workers) as evaluate:
        return branch_and_bound(
            evaluate,
            d,
            nu,
            target,
            spread_t,
            radius,
            max_cells,
            max_seconds,
            batch,
            order,
            start,
            split_weights,
            store,
        )


class _NotCertified(Exception):
    """Carries a failed certificate out of `cached_json` (failures are not stored)."""

    def __init__(self, certificate: RateCertificate) -> None:
        super().__init__(certificate.reason)
        self.certificate = certificate


_STORED = (
    "certified",
    "upper",
    "lower_found",
    "spread_upper",
    "spread_lower_found",
    "cells",
    "evaluated",
    "seconds",
    "target",
    "spread_target",
    "tube_radius",
)


#: Options of `certify_rate` that do not change its result (not part of the cache key).
_NOT_KEYED = ("workers", "checkpoint", "checkpoint_seconds")


def cached_certificate(F: ca.Function, anc: AncillaryFeedback, **options: Any) -> RateCertificate:
    """`certify_rate(F, anc, **options)`, from the disk cache when a certificate was stored for it.

    The entry (the `certificate` section of `etmpc_gym.cache`, keyed by `CERTIFICATE_FORMAT`, the
    serialised RK4 map, the metric, the target dynamics, the regions and every option) keeps the numbers,
    not the cells (`cell_lo`/`cell_hi` are `None` on a load). Only certificates that closed are stored:
    a failure (a budget, a disproved target) is recomputed the next time.
    """
    from etmpc_gym.cache import cached_json, section
    from etmpc_gym.cache_keys import canonical, content_key

    key = {
        "F": F.serialize().encode(),
        "P": anc.P,
        "A_star": anc.A_star,
        "x_lo": anc.x_lo,
        "x_hi": anc.x_hi,
        "u_lo": anc.u_lo,
        "u_hi": anc.u_hi,
        "rho": anc.rho,
        "input_spread": anc.input_spread,
        "tube_radius": anc.tube_radius,
        # Neither the processes that evaluate the cells nor a checkpoint change the result.
        "options": {k: v for k, v in sorted(options.items()) if k not in _NOT_KEYED},
    }

    def compute() -> RateCertificate:
        result = certify_rate(F, anc, **options)
        if not result.certified:
            raise _NotCertified(result)
        return result

    def decode(stored: Any) -> RateCertificate:
        values = {name: stored[name] for name in _STORED}
        for name in ("spread_upper", "spread_lower_found", "spread_target"):
            values[name] = np.array(values[name], dtype=float)
        return RateCertificate(**values)

    try:
        return cached_json(
            lambda: section("certificate") / f"{content_key(CERTIFICATE_FORMAT, key)}.json",
            "tube certificate",
            {"format": CERTIFICATE_FORMAT, "key": canonical(key)},
            "certificate",
            decode,
            compute,
            lambda cert: {name: canonical(getattr(cert, name)) for name in _STORED},
        )
    except _NotCertified as failed:
        return failed.certificate


#: Targets tried by `certified_ancillary`: the design's rate, then rates with `1 - rho` shrunk by these.
MARGIN_STEPS = (1.0, 0.75, 0.5, 0.3)


def certified_ancillary(
    F: ca.Function,
    anc: AncillaryFeedback,
    gamma: float | None = None,
    *,
    margin_steps: tuple[float, ...] = MARGIN_STEPS,
    spread_factor: float = 1.05,
    cache: bool = True,
    **options: Any,
) -> tuple[AncillaryFeedback, RateCertificate]:
    """The design with a proven rate and spread (`certificate="certified"`), or unchanged with the reason.

    Each target `rho_T = 1 - (1 - anc.rho) s`, `s` in `margin_steps`, is tried on the tube of its own
    radius `c_w / (1 - rho_T)` (`c_w = disturbance_gain gamma`), with the spreads `spread_factor` times
    the design's; the first that closes gives the design its proven bound `rho = upper <= rho_T` (valid on
    the tube of radius `c_w / (1 - upper)`, which lies inside the one proven) and the proven spreads.

    Args:
        F: The RK4 map.
        anc: The (falsified) design.
        gamma: The disturbance bound the tube is for; default the design's own,
            `tube_radius (1 - rho) / disturbance_gain` (its fixed point).
        margin_steps: Factors of the contraction margin tried, each in `(0, 1]`.
        spread_factor: Spread targets relative to the design's spreads (>= 1).
        cache: Use the disk cache (`cached_certificate`).
        **options: Budgets and options of `certify_rate` (`max_cells`, `max_seconds`, `batch`, `order`,
            `workers`, `split_weights`, `checkpoint`: a path `dir/name.npz` stands for one file per target,
            `dir/name-target<rho_T>.npz`).

    Returns:
        The design (certified, or `anc` itself) and the last certificate tried.

    Raises:
        ValueError: On invalid arguments.
    """
    if gamma is None:
        gamma = anc.tube_radius * (1.0 - anc.rho) / anc.disturbance_gain
    if not (math.isfinite(gamma) and gamma >= 0):
        raise ValueError(f"gamma must be finite and >= 0, got {gamma!r}")
    if not margin_steps or not all(0 < s <= 1 for s in margin_steps):
        raise ValueError(f"margin_steps must be factors in (0, 1], got {margin_steps!r}")
    if not (math.isfinite(spread_factor) and spread_factor >= 1):
        raise ValueError(f"spread_factor must be finite and >= 1, got {spread_factor!r}")
    run = cached_certificate if cache else certify_rate
    checkpoint = options.pop("checkpoint", None)
    result = None
    for step in margin_steps:
        rho_t = 1.0 - (1.0 - anc.rho) * step
        radius = anc.disturbance_gain * gamma / (1.0 - rho_t)
        if checkpoint is not None:  # one file per target
            path = Path(checkpoint)
            options["checkpoint"] = path.with_name(f"{path.stem}-target{rho_t:.8f}{path.suffix}")
        result = run(
            F,
            anc,
            target=rho_t,
            spread_target=anc.input_spread * spread_factor,
            tube_radius=radius,
            **options,
        )
        if result.certified:
            _log.info(
                "tube rate certified: %.6g <= %.6g (found %.6g) over %d cells in %.1f s",
                result.upper,
                rho_t,
                result.lower_found,
                result.cells,
                result.seconds,
            )
            certified = dataclasses.replace(
                anc,
                rho=float(result.upper),
                rho_found=float(max(anc.rho_found, result.lower_found)),
                input_spread=np.maximum(result.spread_upper, anc.input_spread),
                tube_radius=float(radius),
                certificate="certified",
            )
            return certified, result
        _log.info("tube rate %.6g not certified: %s", rho_t, result.reason)
    return anc, result


def proven_disturbance(anc: AncillaryFeedback) -> float:
    """The largest disturbance bound whose limit tube lies in the tube `anc`'s rate holds on.

    `anc.rho` is a supremum over deviations `||e||_P <= anc.tube_radius` (proven there for a
    `certificate="certified"` design, found there for a falsified one). The tube of a disturbance
    `gamma` reaches `disturbance_gain gamma / (1 - rho)`, so the rate covers it for

        gamma <= tube_radius (1 - rho) / disturbance_gain,

    and a robust-feasibility bound (`RobustDesign.robust_bound`) is backed by the rate only up to this
    value: for a design from `certified_ancillary(F, anc, gamma)` it is at least `gamma`.

    Raises:
        ValueError: On a design whose rate does not contract (`rho >= 1`) or a gain of 0.
    """
    if not (anc.rho < 1 and anc.disturbance_gain > 0):
        raise ValueError(
            f"anc must contract (rho < 1, got {anc.rho!r}) with disturbance_gain > 0 (got "
            f"{anc.disturbance_gain!r})"
        )
    return float(anc.tube_radius * (1.0 - anc.rho) / anc.disturbance_gain)
