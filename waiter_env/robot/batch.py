"""Inverse dynamics of a batch of states in one call: pinocchio's ``rneaInParallel`` on one thread.

It runs the same rnea as ``pin.rnea`` sample by sample: the torques are bit for bit those of the
loop (tests/waiter_env/test_control.py checks it on the installed build), without 25 calls' worth
of Python per env step.

pinocchio's parallel algorithms first call its ``set_default_omp_options``: ``omp_set_num_threads``
and ``omp_set_dynamic(0)`` on the calling thread. pinocchio and torch load the same OpenMP runtime
(both need ``libgomp.so.1``), so left as it is, the call would quietly cut torch's own threads on
that thread to one. Each call puts both settings back. Where the runtime's functions cannot be
found through pinocchio's extension, callers use the loop (``BatchRnea.available``).
"""
from __future__ import annotations

import ctypes
import functools
import sys

import numpy as np
import pinocchio as pin


@functools.cache
def _openmp_settings():
    """(get_threads, set_threads, get_dynamic, set_dynamic) of the OpenMP runtime that pinocchio's
    extension calls, or None."""
    if not hasattr(pin, "rneaInParallel"):  # a pinocchio built without OpenMP
        return None
    try:
        # dlsym on the extension's handle searches its dependencies: the runtime it was linked to
        lib = ctypes.CDLL(sys.modules[pin.rnea.__module__].__file__)
        return lib.omp_get_max_threads, lib.omp_set_num_threads, lib.omp_get_dynamic, lib.omp_set_dynamic
    except (AttributeError, KeyError, OSError, TypeError):
        return None


class BatchRnea:
    """``pin.rnea`` of a model for states (k, 6), as (k, 6) torques N m, without friction.

    ``available`` is False where the OpenMP runtime's functions cannot be found (then use the
    loop). The model's copy in the pool is made on the first call: change the model's inertias
    after that and the batch keeps the old ones, so make a new BatchRnea
    (``RobotModel.with_parameters`` makes a new model anyway)."""

    def __init__(self, model: pin.Model):
        self.model = model
        self._pool: pin.ModelPool | None = None

    @property
    def available(self) -> bool:
        return _openmp_settings() is not None

    def __call__(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        get_threads, set_threads, get_dynamic, set_dynamic = _openmp_settings()
        if self._pool is None:
            self._pool = pin.ModelPool(self.model, 1)
        tau = np.empty(np.shape(q))
        threads, dynamic = get_threads(), get_dynamic()
        try:  # pinocchio's columns are samples: the transposes are views, not copies
            pin.rneaInParallel(1, self._pool, q.T, qd.T, qdd.T, tau.T)
        finally:
            set_threads(threads)
            set_dynamic(dynamic)
        return tau

    def __getstate__(self) -> dict:
        return {"model": self.model}  # the pool is made again

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["model"])
