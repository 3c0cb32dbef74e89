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
