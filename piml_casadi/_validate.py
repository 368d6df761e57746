"""Checks of option values shared by the configuration classes and the command-line interface.

Each check returns the value as a plain Python ``int`` or ``float`` (so that configurations hold
JSON-serialisable numbers) or raises :class:`~piml_casadi.ConfigError` with a one-line message that
names the option in backticks, says what it must be, and shows the value given, for example
``"`n_points` must be an integer >= 3; got 2."``. ``bool`` is never accepted as a number, although
Python counts it as one: ``True`` given for a count is a mistake, not the count 1.
"""

from __future__ import annotations

import math
import numbers

from ._errors import ConfigError

__all__ = ["check_fraction", "check_int", "check_nonnegative", "check_number", "check_positive"]


def check_int(value: object, name: str, *, minimum: int | None = None, maximum: int | None = None,
              reason: str = "") -> int:
    """Check that ``value`` is an integer (numpy's included, ``bool`` not) within the bounds given.

    Parameters
    ----------
    value
        The value to check.
    name
        The option's name, as the user gave it (``"n_points"``, ``"--points"``).
    minimum, maximum : int, optional
        Inclusive bounds.
    reason : str
        Appended to the requirement in the message, such as ``"(both ends and one inside)"``.

    Returns
    -------
    int

    Raises
    ------
    ConfigError
        If ``value`` is not an integer or lies outside the bounds.
    """
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ok and minimum is not None:
        ok = value >= minimum
    if ok and maximum is not None:
        ok = value <= maximum
    if not ok:
        if minimum is not None and maximum is not None:
            bound = f" in [{minimum}, {maximum}]"
        elif minimum is not None:
            bound = f" >= {minimum}"
        elif maximum is not None:
            bound = f" <= {maximum}"
        else:
            bound = ""
        raise ConfigError(f"`{name}` must be an integer{bound}{' ' + reason if reason else ''}; got {value!r}.")
    return int(value)  # type: ignore[call-overload]


def check_number(value: object, name: str, *, low: float | None = None, high: float | None = None,
                 closed: str = "", unit: str = "") -> float:
    """Check that ``value`` is a finite real number (``bool`` not) within the bounds given.

    Parameters
    ----------
    value
        The value to check.
    name
        The option's name, as the user gave it.
    low, high : float, optional
        Bounds, open unless ``closed`` holds ``"low"`` or ``"high"`` (``"lowhigh"`` closes both).
    closed : str
        Which bounds are inclusive.
    unit : str
        What the number counts, for the message (``"seconds"``).

    Returns
    -------
    float

    Raises
    ------
    ConfigError
        If ``value`` is not a finite real number or lies outside the bounds.
    """
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))
    if ok and low is not None:
        ok = float(value) >= low if "low" in closed else float(value) > low  # type: ignore[arg-type]
    if ok and high is not None:
        ok = float(value) <= high if "high" in closed else float(value) < high  # type: ignore[arg-type]
    if not ok:
        noun = f"number of {unit}" if unit else "number"
        if low == 0 and high is None:
            what = f"a {'non-negative' if 'low' in closed else 'positive'} finite {noun}"
        elif low is not None and high is not None:
            what = (f"a {noun} in {'[' if 'low' in closed else '('}{low:g}, {high:g}"
                    f"{']' if 'high' in closed else ')'}")
        elif low is not None:
            what = f"a finite {noun} {'>=' if 'low' in closed else '>'} {low:g}"
        elif high is not None:
            what = f"a finite {noun} {'<=' if 'high' in closed else '<'} {high:g}"
        else:
            what = f"a finite {noun}"
        raise ConfigError(f"`{name}` must be {what}; got {value!r}.")
    return float(value)  # type: ignore[arg-type]


def check_positive(value: object, name: str, *, unit: str = "") -> float:
    """Check that ``value`` is a finite number > 0 and return it as a float; see :func:`check_number`.

    Raises
    ------
    ConfigError
        ``"`name` must be a positive finite number[ of unit]; got value."``
    """
    return check_number(value, name, low=0.0, unit=unit)


def check_nonnegative(value: object, name: str, *, unit: str = "") -> float:
    """Check that ``value`` is a finite number >= 0 and return it as a float; see :func:`check_number`.

    Raises
    ------
    ConfigError
        ``"`name` must be a non-negative finite number[ of unit]; got value."``
    """
    return check_number(value, name, low=0.0, closed="low", unit=unit)


def check_fraction(value: object, name: str, *, closed: str = "") -> float:
    """Check that ``value`` lies in (0, 1) and return it as a float; see :func:`check_number`.

    ``closed`` (``"low"``, ``"high"``, ``"lowhigh"``) includes 0, 1 or both.

    Raises
    ------
    ConfigError
        ``"`name` must be a number in (0, 1); got value."``
    """
    return check_number(value, name, low=0.0, high=1.0, closed=closed)
