"""The exceptions formatrix raises for bad input and degenerate mathematics.

Every error a user can provoke is one of these. They subclass the built-in
:class:`ValueError` / :class:`TypeError`, so ``except ValueError`` keeps working.
"""

from __future__ import annotations

import difflib

__all__ = [
    "FormatrixError",
    "FormatrixValueError",
    "FormatrixTypeError",
    "GraphError",
    "DegenerateConfigurationError",
    "RigidityError",
    "ScenarioError",
    "StudyError",
    "SimulationError",
    "StiffnessWarning",
    "suggest",
]


class FormatrixError(Exception):
    """Base class of every formatrix error."""


class FormatrixValueError(FormatrixError, ValueError):
    """A value has the right type but is not allowed (wrong shape, sign, range)."""


class FormatrixTypeError(FormatrixError, TypeError):
    """A value has the wrong type."""


class GraphError(FormatrixValueError):
    """A graph is malformed: self-loop, duplicate edge, index out of range, disconnected."""


class DegenerateConfigurationError(FormatrixValueError):
    """The mathematics is undefined at this configuration (e.g. two agents coincide, z = 0)."""


class RigidityError(FormatrixValueError):
    """A controller needs a rigidity property that the graph or the target lacks."""


class ScenarioError(FormatrixValueError):
    """A scenario file or dictionary is invalid; the message names the key."""


class StudyError(FormatrixValueError):
    """A study file or dictionary is invalid; the message names the file, the section and the key."""


class SimulationError(FormatrixError, RuntimeError):
    """A run could not be carried out (raised only where no partial result can be kept)."""


class StiffnessWarning(UserWarning):
    """An explicit integrator crawls on a stiff team; the message suggests an implicit method."""


def suggest(word: str, options) -> str:
    """Return ``" (did you mean 'x'?)"`` for the closest option, or ``""``.

    >>> suggest("dampin", ["damping", "mu"])
    " (did you mean 'damping'?)"
    """
    opts = [str(o) for o in options]
    lower = {o.lower(): o for o in opts}
    if str(word).lower() in lower and str(word) not in opts:
        return f" (did you mean {lower[str(word).lower()]!r}?)"
    close = difflib.get_close_matches(str(word), opts, n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""
