"""Argument checks shared by the package: one place for each rule, one wording for each message."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "ArgumentTypeError",
    "choice",
    "finite_vector",
    "integer",
    "positive_seconds",
    "real_number",
    "real_vector",
    "spd_matrix",
    "switch",
]


class ArgumentTypeError(TypeError, ValueError):
    """An argument of the wrong type.

    A `TypeError`, and a `ValueError` for the callers that take bad input as one (the command line's exit
    code 2, a benchmark task that is not applicable).
    """


def positive_seconds(value: object, name: str = "dt") -> float:
    """A duration in seconds: a real number (Python or numpy, e.g. `np.float32`), finite and > 0.

    Raises:
        ValueError: A bool (`True` is not 1 s), a non-number, a non-finite or non-positive value.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise ValueError(
            f"{name} must be a finite number > 0 seconds (int, float or a numpy float; not a bool), "
            f"got {value!r} of type {type(value).__name__}"
        )
    seconds = float(value)
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"{name} must be a finite number > 0 seconds, got {value!r}")
    return seconds


def _float_array(value: object, name: str, wanted: str) -> np.ndarray:
    """`value` as a new float array; a value that is not real numbers (strings, complex, ragged) is refused.

    Raises:
        ArgumentTypeError: It does not convert, or holds booleans, complex numbers or masked entries.
    """
    if isinstance(value, str | bytes | dict) or np.ma.isMaskedArray(value):
        raise ArgumentTypeError(f"{name} must be {wanted}, got {type(value).__name__} {value!r:.60}")
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":
            raise TypeError(f"dtype {raw.dtype}")
        return np.array(raw, dtype=float)
    except (TypeError, ValueError) as err:
        raise ArgumentTypeError(f"{name} must be {wanted}, got {value!r:.60} ({err})") from None


def spd_matrix(value: np.ndarray | list, name: str, size: int | None = None) -> np.ndarray:
    """A symmetric positive definite weight, from a matrix or its diagonal.

    Args:
        value: A square matrix, or a vector taken as its diagonal.
        name: The argument's name, for the error message.
        size: The required dimension (`None`: any).

    Returns:
        A new float array, exactly symmetric.

    Raises:
        ValueError: Wrong shape, non-finite, not symmetric or not positive definite.
    """
    array = _float_array(value, name, "a square matrix or its diagonal")
    if array.ndim == 1:
        array = np.diag(array)
    if array.ndim != 2 or array.shape[0] != array.shape[1] or (size is not None and array.shape[0] != size):
        wanted = f"({size}, {size}) or a diagonal of length {size}" if size is not None else "square"
        raise ValueError(f"{name} must be {wanted}, got shape {array.shape}")
    if array.size == 0:
        raise ValueError(f"{name} must not be empty (a square matrix or its diagonal)")
    if not np.all(np.isfinite(array)) or not np.allclose(array, array.T):
        raise ValueError(f"{name} must be finite and symmetric")
    if np.linalg.eigvalsh(array).min() <= 0:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue > 0)")
    return (array + array.T) / 2


def finite_vector(value: np.ndarray | list, size: int, name: str) -> np.ndarray:
    """A finite float vector of length `size` (a new array).

    Raises:
        ValueError: Wrong length or a non-finite entry.
    """
    array = _float_array(value, name, f"{size} real numbers").reshape(-1)
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {np.shape(value)}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


def _interval(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    if low is None and high is None:
        return "any finite value"
    left = "-inf" if low is None else f"{low:g}"
    right = "inf" if high is None else f"{high:g}"
    opening = "(" if low_open or low is None else "["
    closing = ")" if high_open or high is None else "]"
    return f"{opening}{left}, {right}{closing}"


def real_number(
    value: object,
    name: str,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """A finite real number (Python or numpy, not a bool) in the interval from `low` to `high`.

    Args:
        value: The value given.
        name: The argument's name, for the message.
        low: The smallest value allowed (`None`: no bound).
        high: The largest value allowed (`None`: no bound).
        low_open: `low` itself is not allowed.
        high_open: `high` itself is not allowed.

    Returns:
        `value` as a float.

    Raises:
        ArgumentTypeError: A bool, a string, a complex or any other non-real value.
        ValueError: A non-finite value or one outside the interval; the message names `name` and it.
    """
    allowed = _interval(low, high, low_open, high_open)
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise ArgumentTypeError(
            f"{name} must be a real number in {allowed} (int, float or a numpy number; not a bool), got "
            f"{value!r:.60} of type {type(value).__name__}"
        )
    number = float(value)
    inside = math.isfinite(number)
    if inside and low is not None:
        inside = number > low if low_open else number >= low
    if inside and high is not None:
        inside = number < high if high_open else number <= high
    if not inside:
        raise ValueError(f"{name} must be finite and in {allowed}, got {value!r}")
    return number


def integer(value: object, name: str, low: int | None = None, high: int | None = None) -> int:
    """An integer (Python or numpy, not a bool, not a float) in `[low, high]`.

    Raises:
        ArgumentTypeError: A bool, a float (even `3.0`), a string or any other non-integer.
        ValueError: An integer outside `[low, high]`; the message names `name` and the range.
    """
    allowed = _interval(low, high, False, False)
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise ArgumentTypeError(
            f"{name} must be an integer in {allowed} (not a bool or a float), got {value!r:.60} of type "
            f"{type(value).__name__}"
        )
    number = int(value)
    if (low is not None and number < low) or (high is not None and number > high):
        raise ValueError(f"{name} must be an integer in {allowed}, got {value!r}")
    return number


def switch(value: object, name: str) -> bool:
    """A boolean switch: `True`/`False` (or numpy's), nothing that is merely truthy such as `"abc"` or `1`.

    Raises:
        ArgumentTypeError: Anything else.
    """
    if not isinstance(value, bool | np.bool_):
        raise ArgumentTypeError(
            f"{name} must be True or False, got {value!r:.60} of type {type(value).__name__}"
        )
    return bool(value)


def real_vector(value: object, size: int, name: str, *, shape_only: bool = False) -> np.ndarray:
    """A float vector of exactly `size` real numbers, given as a 1-D sequence or array (a new array).

    Strings, complex numbers, masked arrays and booleans are refused rather than converted (`"1"` to 1.0, a
    complex to its real part, a masked entry to the value under its mask, `True` to 1.0), and so is any
    other shape (a `(2, 2)` array is not 4 numbers).

    Args:
        value: The value given.
        size: Its length.
        name: The argument's name, for the messages.
        shape_only: Check the type and the shape only, not finiteness (the caller checks it).

    Raises:
        ArgumentTypeError: Not real numbers.
        ValueError: Another shape, or (unless `shape_only`) a non-finite entry.
    """
    array = _float_array(value, name, f"a vector of {size} real numbers")
    if array.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got shape {array.shape}")
    if not shape_only and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array}")
    return array


def choice(value: object, allowed: tuple[str, ...], name: str) -> str:
    """One of the names `allowed` (a string; an array or a number is refused, never compared).

    Raises:
        ArgumentTypeError: Not a string.
        ValueError: Not one of `allowed`.
    """
    if not isinstance(value, str):
        raise ArgumentTypeError(f"{name} must be one of {allowed}, got {type(value).__name__} {value!r:.60}")
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    return value


def check_reset_options(options: Any, allowed: tuple[str, ...]) -> dict[str, Any]:
    """`reset`'s `options` as a dict, refusing a non-mapping and any key not in `allowed`.

    Raises:
        ArgumentTypeError: `options` is neither `None` nor a mapping.
        ValueError: An unknown key (the message lists the allowed ones).
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ArgumentTypeError(
            f"reset options must be a dict or None, got {type(options).__name__} {options!r:.60}"
        )
    unknown = [key for key in options if key not in allowed]
    if unknown:
        raise ValueError(
            f"unknown reset option(s) {', '.join(map(repr, unknown))}; the options are "
            f"{', '.join(map(repr, allowed))}"
        )
    return dict(options)
