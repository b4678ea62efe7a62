"""Tire models: simplified Pacejka curves, the paper's tasks, and the grip schedule.

``F = D sin(C atan(B s))`` with slip ``s`` in rad and force in N (paper eq. (forces)).
Evaluates on float arrays and on object arrays of pydrake AutoDiffXd / Expression
(``np.sin``/``np.arctan`` dispatch to the element).

Front tires of the paper's tasks
--------------------------------
The paper (and ``data/pacejka_tasks.json``) gives only REAR tire curves.  Rule used here for
the front tire of every task: same ``B`` and ``C`` as the rear, and::

    D_f = D_r * l_r / l_f

i.e. the peak force scales with the static axle load: the front axle carries
``m g l_r / (l_f + l_r)``, the rear ``m g l_f / (l_f + l_r)``.  With the paper's
``l_r = 0.033``, ``l_f = 0.029`` the factor is 1.138.

Grip schedule
-------------
:class:`GripSchedule` scales ``D`` (front and rear) by ``factor`` over the part of each lap
whose progress fraction ``p = (s mod L) / L`` lies in ``[start, end)`` (an interval with
``start > end`` wraps through the start/finish line).  The paper's "grip decreases by about
36% in the second half of the track" is ``GripSchedule(0.64, 0.5, 1.0)``
(:meth:`GripSchedule.paper`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from typing import ClassVar, List

import numpy as np

from .race_car import PAPER_PARAMS, CarParams, quiet_on_objects

__all__ = [
    "PacejkaTire",
    "TirePair",
    "GripSchedule",
    "load_pacejka_tasks",
    "base_rear_tire",
    "rear_task_tires",
    "front_from_rear",
    "task_tire_pair",
    "base_tire_pair",
    "all_task_tire_pairs",
]


@dataclass(frozen=True)
class PacejkaTire:
    """``F(s) = D sin(C atan(B s))``; callable on float/AutoDiffXd/Expression (arrays)."""

    B: float
    C: float
    D: float
    #: this class's curves are the compiled plant's (:func:`metampc_drake.models.race_car.compiled_pacejka`)
    PACEJKA: ClassVar[bool] = True

    def __call__(self, s):
        if type(s) is float:  # the plant's one slip at a time, without numpy's scalar overhead
            return self.D * math.sin(self.C * math.atan(self.B * s))
        return self._curve(s)

    @quiet_on_objects
    def _curve(self, s):
        return self.D * np.sin(self.C * np.arctan(self.B * s))

    @quiet_on_objects
    def derivative(self, s):
        """``dF/ds = D C B cos(C atan(B s)) / (1 + B² s²)``."""
        return self.D * self.C * self.B * np.cos(self.C * np.arctan(self.B * s)) / (
            1.0 + (self.B * s) * (self.B * s))

    def scaled(self, factor: float) -> "PacejkaTire":
        """Same curve with the peak ``D`` multiplied by ``factor`` (grip change)."""
        return PacejkaTire(self.B, self.C, self.D * factor)

    @property
    def peak_slip(self) -> float:
        """Slip of the peak force (``C atan(B s) = π/2``), inf if ``C <= 1``."""
        if self.C <= 1.0:
            return float("inf")
        return float(np.tan(np.pi / (2.0 * self.C)) / self.B)

    def as_dict(self) -> dict:
        return {"B": self.B, "C": self.C, "D": self.D}


@dataclass(frozen=True)
class TirePair:
    """Front and rear tire; iterable as ``front, rear = pair``.

    The dynamics accept this or any ``(front, rear)`` pair of callables ``slip -> force``.
    """

    front: PacejkaTire
    rear: PacejkaTire

    def __iter__(self):
        yield self.front
        yield self.rear

    def scaled(self, factor: float) -> "TirePair":
        return TirePair(self.front.scaled(factor), self.rear.scaled(factor))

    @classmethod
    def orca(cls) -> "TirePair":
        """Liniger's ORCA tires (alexliniger/MPCC ``C++/Params/model.json``)."""
        return cls(PacejkaTire(2.579, 1.2, 0.192), PacejkaTire(3.3852, 1.2691, 0.1737))


def load_pacejka_tasks() -> dict:
    """The raw ``data/pacejka_tasks.json`` of the package."""
    text = resources.files("metampc_drake").joinpath("data/pacejka_tasks.json").read_text()
    return json.loads(text)


def base_rear_tire() -> PacejkaTire:
    """The paper's base rear tire (B0, C0, D0) from which the 7 tasks are scaled."""
    b = load_pacejka_tasks()["base"]
    return PacejkaTire(float(b["B"]), float(b["C"]), float(b["D"]))


def rear_task_tires() -> List[PacejkaTire]:
    """The 7 meta-training rear tires of the paper, in file order."""
    return [PacejkaTire(float(t["B"]), float(t["C"]), float(t["D"]))
            for t in load_pacejka_tasks()["tasks"]]


def front_from_rear(rear: PacejkaTire, params: CarParams = PAPER_PARAMS) -> PacejkaTire:
    """Front tire by the static-axle-load rule: same B, C; ``D_f = D_r l_r / l_f``."""
    return PacejkaTire(rear.B, rear.C, rear.D * params.lr / params.lf)


def task_tire_pair(task, params: CarParams = PAPER_PARAMS) -> TirePair:
    """TirePair of a paper task, ``task`` = index 0..6 or a rear :class:`PacejkaTire`."""
    rear = rear_task_tires()[task] if isinstance(task, (int, np.integer)) else task
    return TirePair(front_from_rear(rear, params), rear)


def base_tire_pair(params: CarParams = PAPER_PARAMS) -> TirePair:
    """TirePair of the base tire (nominal model)."""
    return task_tire_pair(base_rear_tire(), params)


def all_task_tire_pairs(params: CarParams = PAPER_PARAMS) -> List[TirePair]:
    return [task_tire_pair(t, params) for t in rear_task_tires()]


@dataclass(frozen=True)
class GripSchedule:
    """Grip factor as a function of track progress.

    ``factor`` applies where the lap fraction ``p`` is in ``[start, end)``; elsewhere 1.
    ``start > end`` means the interval wraps through the start/finish line.
    ``start == end`` is an empty interval, ``(0, 1)`` is the whole lap.
    """

    factor: float = 0.64
    start: float = 0.5
    end: float = 1.0

    def __post_init__(self):
        if not (0.0 <= self.start <= 1.0 and 0.0 <= self.end <= 1.0):
            raise ValueError("GripSchedule start/end are lap fractions in [0, 1]")
        if not self.factor > 0.0:
            raise ValueError("GripSchedule factor must be > 0")

    @classmethod
    def paper(cls) -> "GripSchedule":
        """Grip down by 36% in the second half of each lap (paper §4.2)."""
        return cls(0.64, 0.5, 1.0)

    @classmethod
    def none(cls) -> "GripSchedule":
        return cls(1.0, 0.0, 0.0)

    def active(self, fraction):
        """Boolean (array): is the lap fraction (any real, taken mod 1) inside the interval."""
        p = np.mod(np.asarray(fraction, dtype=float), 1.0)
        if self.start <= self.end:
            return (p >= self.start) & (p < self.end)
        return (p >= self.start) | (p < self.end)

    def factor_at_fraction(self, fraction):
        """Grip factor at lap fraction(s) ``fraction`` (float or array)."""
        out = np.where(self.active(fraction), self.factor, 1.0)
        return float(out) if out.ndim == 0 else out

    def factor_at(self, s, lap_length: float):
        """Grip factor at arc length(s) ``s`` on a lap of ``lap_length`` (s wraps)."""
        return self.factor_at_fraction(np.asarray(s, dtype=float) / lap_length)

    def tires_at(self, tires: TirePair, s: float, lap_length: float) -> TirePair:
        """The tire pair with ``D`` scaled by the grip factor at arc length ``s``."""
        return tires.scaled(float(self.factor_at(float(s), lap_length)))
