"""Estimators a job process rebuilt from their recipes, kept for the next job."""
from __future__ import annotations

from collections import OrderedDict

KEPT_ESTIMATORS = 2  # per cache: a method change keeps the previous method's estimator too


def kept(cache: OrderedDict, key, make):
    """`cache[key]`, made by `make()` when missing; the cache keeps the KEPT_ESTIMATORS most recent."""
    if key not in cache:
        cache[key] = make()
        while len(cache) > KEPT_ESTIMATORS:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return cache[key]
