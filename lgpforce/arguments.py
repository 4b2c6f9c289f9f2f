"""Checks of the Python API's numeric arguments: a ``bool`` is not a number here, although
Python counts it as an ``int``."""

from __future__ import annotations


def is_number(value: object) -> bool:
    """Whether ``value`` is an ``int`` or a ``float`` (not a ``bool``)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def is_count(value: object, least: int) -> bool:
    """Whether ``value`` is an ``int`` (not a ``bool``) of at least ``least``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= least
