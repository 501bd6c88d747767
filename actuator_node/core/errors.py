"""The errors of the actuator's mathematics, each a class a caller decides on (the service turns
them into the wire's error codes; the command line into one-line errors), and the checks of the
numbers they come from."""

from __future__ import annotations

import numpy as np

__all__ = ["ModelError", "RequestError", "RequestShapeError", "SettingError", "as_matrix", "as_vector", "checked_state_space"]


class ModelError(ValueError):
    """Actuator model data that cannot describe (3): a shape, a non-finite entry, not Hurwitz, a dc
    gain that is not the declared one. The message names the field (``actuator.A: ...``)."""


class RequestError(ValueError):
    """A request (plant channel, T_s, Delta U) this actuator cannot answer: out of range, or no
    finite bound. On the wire: ``BAD_VALUE``."""


class SettingError(ValueError):
    """An actuator setting out of range (disclosure control: the rounding digits, the menu)."""


class RequestShapeError(RequestError):
    """A request whose sizes do not fit (A_p not square, B_p not n_p x m, ...). On the wire:
    ``BAD_DIMENSIONS``."""


def as_matrix(value, field: str, shape=(None, None), error: type[ValueError] = RequestShapeError) -> np.ndarray:
    """A finite float64 matrix of ``shape`` (None entries free), or ``error`` naming the field."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise error(f"{field}: expected a matrix of numbers") from None
    if arr.ndim != 2 or 0 in arr.shape:
        raise error(f"{field}: expected a non-empty matrix (rows of numbers), got shape {arr.shape}")
    if any(want is not None and want != got for want, got in zip(shape, arr.shape)):
        want = "x".join("n" if s is None else str(s) for s in shape)
        raise error(f"{field}: expected shape {want}, got {arr.shape[0]}x{arr.shape[1]}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{field}: contains NaN or infinity")
    return arr


def as_vector(value, field: str, length: int | None = None, error: type[ValueError] = RequestShapeError) -> np.ndarray:
    """A finite float64 vector (a number counts as one entry), of ``length`` if given."""
    try:
        arr = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError, OverflowError):
        raise error(f"{field}: expected a number or a list of numbers") from None
    if arr.size == 0 or (length is not None and arr.size != length):
        raise error(f"{field}: expected {length if length is not None else 'some'} value(s), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{field}: contains NaN or infinity")
    return arr


def checked_state_space(A, B, C, D=None, where: str = ""):
    """Checked float64 (A, B, C, D): A square, B with A's rows, C with A's columns, D of C's rows
    and B's columns (zeros if None); ModelError naming the field."""
    A = as_matrix(A, f"{where}A", error=ModelError)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ModelError(f"{where}A: must be square, got {A.shape[0]}x{A.shape[1]}")
    B = as_matrix(B, f"{where}B", (n, None), ModelError)
    C = as_matrix(C, f"{where}C", (None, n), ModelError)
    D = np.zeros((C.shape[0], B.shape[1])) if D is None else as_matrix(D, f"{where}D", (C.shape[0], B.shape[1]),
                                                                       ModelError)
    return A, B, C, D
