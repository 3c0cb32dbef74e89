"""The one error class of the package, and its specialisations.

Every bad input the runtime sees (a malformed map file, an agent on an obstacle, an action out of range,
a joint move with a conflict) raises a ``ScrimpError`` whose message names the file and line, or the
agent and the field, and what was allowed. It subclasses ``ValueError`` so generic callers that catch
``ValueError`` keep working.
"""

from __future__ import annotations


class ScrimpError(ValueError):
    """Base class of every error the SCRIMP runtime raises on bad input."""


class MapFormatError(ScrimpError):
    """A map or scenario file (or text) that cannot be parsed; the message names file and line."""


class InstanceError(ScrimpError):
    """Starts and goals that do not make a valid instance on their map (obstacle, duplicate, unreachable)."""


class ConflictError(ScrimpError):
    """A joint move with a vertex or swap conflict was asked to be executed."""


def integer_array(value: object, what: str, error: type[ScrimpError] = ScrimpError):
    """``value`` as an int64 numpy array; floats are accepted only when finite and integral.

    The one place the package turns user-given numbers (actions, cells) into integers, so nothing is
    silently truncated or wrapped: ``1.5``, ``nan`` or ``1e300`` raises ``error`` naming ``what``.
    """
    import numpy as np

    if isinstance(value, (list, tuple)) and any(isinstance(v, (bool, np.bool_)) for v in np.ravel(np.asarray(value, dtype=object))):
        raise error(f"{what} must be integers, got booleans")
    array = np.asarray(value)
    if array.dtype.kind in "iu":
        if array.dtype.kind == "u" and array.size and array.max() > np.iinfo(np.int64).max:
            raise error(f"{what} must be integers below 2**63, got {array.max()}")
        return array.astype(np.int64, copy=False)
    if array.dtype.kind == "f" and np.all(np.isfinite(array)) and np.all(array == np.round(array)):
        if array.size and np.abs(array).max() >= 2.0**63:  # astype would turn 1e300 into -2**63 (a cell (-9223372036854775808, 4))
            raise error(f"{what} must be integers in the range of int64, got {float(array.flat[np.argmax(np.abs(array))])!r}")
        return array.astype(np.int64)
    raise error(f"{what} must be integers, got {array.dtype} values")
