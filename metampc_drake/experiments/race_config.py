"""The set-up of a race (paper §4.2), one frozen object shared by ``metampc race``, ``evaluate``
and ``figures``: the track, the plant's tires and grip change, the tire BLR's forgetting and change test, the
MPCC configuration (solver, horizon, RTI QP form and tightening, slip bound, band, speed bound), laps, noise seed and
time limit.  Every controller of a race and its ground-truth reference use the same MPCC
configuration (:meth:`RaceConfig.mpcc_settings`): a difference between them is the model's."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..learning.change_test import ChangeTest
from ..control.mpcc import MpccSettings
from ..config.defaults import CHANGE_ALARM, CHANGE_WINDOW, RACE_BAND, RACE_SOLVER, RACE_V_MAX, RTI_EXTRA_ITERATIONS, RTI_ITERATIONS, RTI_QP_SOLVERS, SLIP_MAX, UNSEEN_TIRE, race_backends
from ..models.race_car import PAPER_PARAMS
from ..models.tires import GripSchedule, PacejkaTire, TirePair, front_from_rear
from ..models.track import Track

#: a grip change scales the plant's tire D over this part of every lap (lap fractions; paper §4.2)
GRIP_START, GRIP_END = 0.5, 1.0


@dataclass(frozen=True)
class RaceConfig:
    """What a race is run with (the controller and its checkpoint are chosen apart)."""

    track: str | None = None  #: ORCA JSON file of the track; None: the paper's track
    tire: tuple = UNSEEN_TIRE  #: rear Pacejka (B, C, D) of the plant; front: same B, C, D·l_r/l_f
    grip_change: float | None = None  #: scale the plant's D by this over GRIP_START..GRIP_END of a lap
    forgetting: float | None = None  #: tire BLR forgetting per 120 Hz update; None: 1 (none)
    #: false-alarm probability of the tire BLR's change test; None: CHANGE_ALARM under a grip change,
    #: else off; 0: off (see blr_change_test)
    change_alarm: float | None = None
    solver: str = RACE_SOLVER  #: MPCC solver: rti (the default), or snopt, ipopt (the NLP)
    horizon: int | None = None  #: MPCC horizon N; None: the MPCC's default
    rti_tightening: float = 0.0  #: RTI only: the track band narrowed by this (m) each side
    rti_iterations: int = RTI_ITERATIONS  #: RTI only: QPs per control step
    #: RTI only: QPs added while a plan breaks the dynamics by more than the RTI's max_residual
    rti_extra_iterations: int = RTI_EXTRA_ITERATIONS
    qp_solver: str | None = None  #: RTI only: the QP solver (defaults.RTI_QP_SOLVERS); None: race_backends
    model_backend: str | None = None  #: how the RTI evaluates the model, numpy or numba; None: race_backends
    slip_max: float | None = SLIP_MAX  #: rad, the MPCC's soft slip-angle bound; None: none
    #: m, the MPCC keeps the car's centre within this of the centre line (:meth:`margin`); None: the
    #: whole track less the MPCC's margin
    band: float | None = RACE_BAND
    v_max: float = RACE_V_MAX  #: m/s, the MPCC's bound on v_x and v_θ
    cautious: float = 0.0  #: the cautious mode's κ (a learning controller's; 0: off)
    laps: int = 2
    seed: int = 0  #: process-noise seed
    time_limit: float | None = None  #: stop after this many simulated seconds; None: the lap limit

    def __post_init__(self):
        qp_solver, model_backend = race_backends(self.solver)
        if self.qp_solver is None:
            object.__setattr__(self, "qp_solver", qp_solver)
        if self.model_backend is None:
            object.__setattr__(self, "model_backend", model_backend)
        if self.qp_solver not in RTI_QP_SOLVERS:
            raise ValueError(f"unknown QP solver {self.qp_solver!r}; choose one of {', '.join(RTI_QP_SOLVERS)}")
        for name in ("band", "v_max"):
            value = getattr(self, name)
            if not (value is None and name == "band") and not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.change_alarm is not None and not 0.0 <= self.change_alarm < 1.0:
            raise ValueError(f"change_alarm must be in [0, 1), got {self.change_alarm!r}")
        if self.qp_solver != "clarabel" and self.solver != "rti":
            raise ValueError(f"qp_solver {self.qp_solver!r} is for the rti solver (got {self.solver!r})")

    def load_track(self) -> Track:
        return Track.paper() if self.track is None else Track.from_orca_json(self.track)

    def plant_tires(self, params=PAPER_PARAMS) -> TirePair:
        rear = PacejkaTire(*self.tire)
        return TirePair(front_from_rear(rear, params), rear)

    def grip_schedule(self) -> GripSchedule | None:
        return None if self.grip_change is None else GripSchedule(self.grip_change, GRIP_START, GRIP_END)

    def blr_forgetting(self) -> float:
        """The given forgetting factor, else 1 (none)."""
        return 1.0 if self.forgetting is None else self.forgetting

    def blr_change_test(self) -> ChangeTest | None:
        """The tire BLR's change test: over ``CHANGE_WINDOW`` samples at the given false-alarm
        probability, by default ``CHANGE_ALARM`` under a grip change and none otherwise."""
        p = self.change_alarm
        if p is None:
            p = CHANGE_ALARM if self.grip_change is not None else 0.0
        return ChangeTest(CHANGE_WINDOW, float(p)) if p > 0.0 else None

    def margin(self, track: Track | None = None) -> float:
        """The MPCC's distance of the car's centre from each edge (m): the track's narrowest half
        width less ``band``, and at least :class:`MpccSettings`' margin (``track``: the race's, by
        default :meth:`load_track`)."""
        nominal = MpccSettings().margin
        if self.band is None:
            return nominal
        track = self.load_track() if track is None else track
        return max(nominal, track.narrowest_half_width() - self.band)

    def mpcc_settings(self, track: Track | None = None) -> MpccSettings:
        """The MPCC settings of every controller of the race and of its reference (``track``: the
        race's, by default :meth:`load_track`, for the band)."""
        changes = {"solver": self.solver, "slip_max": self.slip_max, "cautious": float(self.cautious),
                   "model_backend": self.model_backend, "margin": self.margin(track), "v_max": float(self.v_max)}
        if self.solver == "rti":
            changes.update(rti_tightening=float(self.rti_tightening),
                           rti_iterations=int(self.rti_iterations), rti_extra_iterations=int(self.rti_extra_iterations),
                           qp_solver=self.qp_solver)
        if self.horizon is not None:
            changes["horizon"] = self.horizon
        return MpccSettings.make(**changes)

    def describe_mpcc(self, track: Track | None = None) -> dict:
        """The MPCC configuration as recorded in results (JSON-able)."""
        rti = self.solver == "rti"
        s = self.mpcc_settings(track)
        return {"solver": self.solver, "horizon": int(s.horizon),
                "rti_tightening_m": float(self.rti_tightening) if rti else None,
                "rti_iterations": int(self.rti_iterations) if rti else None,
                "rti_extra_iterations": int(self.rti_extra_iterations) if rti else None,
                "qp_solver": self.qp_solver if rti else None, "model_backend": self.model_backend,
                "slip_max_rad": self.slip_max, "cautious": float(self.cautious), "band_m": self.band,
                "margin_m": float(s.margin), "v_max": float(s.bounds.v_max)}
