"""Sums that are the same on every machine.

numpy's reductions (sum, mean, std, dot, @) add in an order chosen by the CPU's vector units and
the array's length, and some of its transcendental functions (arctan2, power, ...) use
vectorised approximations on some CPUs: the last bits of their results differ between machines.
Whatever feeds the physics or a decision of a run (a relaxation criterion, a drag sample, a
summary) goes through these instead: math.fsum is exactly rounded, so independent of any order.
"""

from __future__ import annotations

import math

import numpy as np


def fsum(a, axis: int | None = None):
    """The exactly rounded sum of a (all of it, or along `axis`)."""
    a = np.asarray(a, np.float64)
    if axis is None:
        return math.fsum(a.ravel())
    return np.apply_along_axis(math.fsum, axis, a) if a.shape[axis] else np.zeros(np.delete(a.shape, axis))


def fmean(a, axis: int | None = None):
    """The mean from the exactly rounded sum."""
    a = np.asarray(a, np.float64)
    n = a.size if axis is None else a.shape[axis]
    return fsum(a, axis) / n


def fstd(a, ddof: int = 0) -> float:
    """The standard deviation of a 1-D array, from exactly rounded sums."""
    a = np.asarray(a, np.float64)
    m = fmean(a)
    return math.sqrt(fsum((a - m) * (a - m)) / (len(a) - ddof))
