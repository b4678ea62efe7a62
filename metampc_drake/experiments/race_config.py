"""The set-up of a race (paper §4.2), one frozen object shared by ``metampc race``, ``evaluate``
and ``figures``: the track, the plant's tires and grip change, the tire BLR's forgetting, the
MPCC (solver, horizon, RTI QP form and tightening), laps, noise seed and time limit."""

from __future__ import annotations

from dataclasses import dataclass

from ..defaults import GRIP_FORGETTING, RTI_QP_FORMS, UNSEEN_TIRE
from ..models.race_car import PAPER_PARAMS
from ..models.tires import GripSchedule, PacejkaTire, TirePair, front_from_rear
from ..models.track import Track

#: a grip change scales the plant's tire D over this part of every lap (lap fractions; paper §4.2)
GRIP_START, GRIP_END = 0.5, 1.0


def rti_deviation_of(controller: str) -> bool:
    """The RTI QP formulation of a controller (``MpccSettings.make(rti_deviation=...)``): the ground truth, whose
    model is exact, solves each QP in the deviation variables, to its tolerance; the controllers
    with model error (nominal, learned) keep the QP in the plan's variables, whose early stop
    leaves the plan at a centred interior point, a margin they need (see docs/mpcc.md, "RTI QP
    variables")."""
    return controller == "ground-truth"


def rti_deviation_for(controller: str, rti_qp: str = "auto") -> bool:
    """``MpccSettings.make(rti_deviation=...)`` of ``controller`` under the ``--rti-qp`` choice ``rti_qp``."""
    if rti_qp not in RTI_QP_FORMS:
        raise ValueError(f"unknown RTI QP form {rti_qp!r}; choose one of {', '.join(RTI_QP_FORMS)}")
    return rti_deviation_of(controller) if rti_qp == "auto" else rti_qp == "deviation"


@dataclass(frozen=True)
class RaceConfig:
    """What a race is run with (the controller and its checkpoint are chosen apart)."""

    track: str | None = None  #: ORCA JSON file of the track; None: the paper's track
    tire: tuple = UNSEEN_TIRE  #: rear Pacejka (B, C, D) of the plant; front: same B, C, D·l_r/l_f
    grip_change: float | None = None  #: scale the plant's D by this over GRIP_START..GRIP_END of a lap
    forgetting: float | None = None  #: tire BLR forgetting per 120 Hz update; None: see blr_forgetting
    solver: str = "snopt"  #: MPCC solver: snopt, ipopt (the NLP) or rti
    horizon: int | None = None  #: MPCC horizon N; None: the MPCC's default
    rti_qp: str = "auto"  #: RTI QP form of the controller (defaults.RTI_QP_FORMS)
    rti_tightening: float = 0.0  #: RTI only: the controller's track band narrowed by this (m) each side
    laps: int = 2
    seed: int = 0  #: process-noise seed
    time_limit: float | None = None  #: stop after this many simulated seconds; None: the lap limit

    def load_track(self) -> Track:
        return Track.paper() if self.track is None else Track.from_orca_json(self.track)

    def plant_tires(self, params=PAPER_PARAMS) -> TirePair:
        rear = PacejkaTire(*self.tire)
        return TirePair(front_from_rear(rear, params), rear)

    def grip_schedule(self) -> GripSchedule | None:
        return None if self.grip_change is None else GripSchedule(self.grip_change, GRIP_START, GRIP_END)

    def blr_forgetting(self) -> float:
        """The given forgetting factor, else 1 (none) or, under a grip change, ``GRIP_FORGETTING``."""
        if self.forgetting is not None:
            return self.forgetting
        return 1.0 if self.grip_change is None else GRIP_FORGETTING

    def rti_deviation(self, controller: str) -> bool:
        """``MpccSettings.make(rti_deviation=...)`` of ``controller`` under :attr:`rti_qp`."""
        return rti_deviation_for(controller, self.rti_qp)
