"""The set-up of a race (paper §4.2), one frozen object shared by ``metampc race``, ``evaluate`` and
``figures``: the track, the plant's tires and grip change, the tire BLR's forgetting and change
test, laps, noise seed and time limit, and the MPCC's settings (:class:`MpccSettings`, held, not
copied: ``RaceConfig().mpcc`` is ``MpccSettings()``, the library's defaults).  Every controller of a
race and its ground-truth reference use ``mpcc``: a difference between them is the model's.  It
prints as TOML and reads back (:mod:`metampc_drake.config.toml`; ``metampc race --print-config``,
``--config FILE``, ``--set key=value``)."""

from __future__ import annotations

from dataclasses import dataclass

from ..config.fields import Settings, setting
from ..control.mpcc import MpccSettings
from ..learning.change_test import ChangeTest
from ..models.race_car import PAPER_PARAMS
from ..models.tires import GripSchedule, PacejkaTire, TirePair, base_rear_tire, front_from_rear
from ..models.track import Track

__all__ = ["RaceConfig", "UNSEEN_TIRE", "CHANGE_ALARM", "GRIP_START", "GRIP_END", "TIRE_FACTOR"]

#: a grip change scales the plant's tire D over this part of every lap (lap fractions; paper §4.2)
GRIP_START, GRIP_END = 0.5, 1.0
#: the main job's rear tire: the base tire (3.3204, 1.0617, 0.2055) with B, C, D each × 1.2, none
#: of the 7 meta-training tasks
UNSEEN_TIRE = (3.9846, 1.274, 0.2466)
#: the tire BLR's change test's false-alarm probability per test under a grip change
#: (:class:`~metampc_drake.learning.change_test.ChangeTest`; docs/results.md, "Grip change")
CHANGE_ALARM = 1e-3
#: plausible tires: each of B, C, D within this factor of the base rear tire (the 7 training tasks
#: scale it by 0.8..1.2; a tire far outside is not a car this model describes)
TIRE_FACTOR = 4.0


@dataclass(frozen=True)
class RaceConfig(Settings):
    """What a race is run with (the controller and its checkpoint are chosen apart); field by field
    in docs/race_car.md, "A race's configuration"."""

    track: str | None = setting(None, kind=str, optional=True, doc="ORCA JSON file of the track; none: the paper's "
                                "track")
    tire: tuple = setting(UNSEEN_TIRE, kind=tuple, length=3, lo=0.0, lo_open=True,
                          doc="the plant's rear Pacejka tire (B, C, D); the front: the same B, C and D·l_r/l_f")
    grip_change: float | None = setting(None, lo=0.0, hi=1.5, lo_open=True, optional=True,
                                        doc="scale the plant's peak force D by this over the second half of every "
                                            "lap (none: no change)")
    forgetting: float = setting(1.0, lo=0.0, hi=1.0, lo_open=True, doc="the tire BLR's forgetting factor per update "
                                "(1: none)")
    change_alarm: float | None = setting(None, lo=0.0, hi=1.0, hi_open=True, optional=True,
                                         doc="the tire BLR's change test: false-alarm probability per test (0: off; "
                                             f"none: {CHANGE_ALARM:g} under a grip change, else off)")
    change_window: int = setting(6, kind=int, lo=1, hi=1000, doc="the tire BLR's change test: normalized innovations "
                                 "(samples at 120 Hz, 6: 50 ms) summed by its χ² test")
    laps: int = setting(2, kind=int, lo=1, hi=20, doc="laps to race")
    seed: int = setting(0, kind=int, lo=0, hi=2 ** 32 - 1, doc="the process noise's seed (Drake's 32-bit generator)")
    time_limit: float | None = setting(None, lo=0.0, lo_open=True, optional=True,
                                       doc="stop after this many simulated seconds (none: the lap limit)", unit="s")
    mpcc: MpccSettings = setting(kind=MpccSettings, doc="the MPCC of every controller and of the reference")

    def check(self):
        base = base_rear_tire()
        for name, value, ref in zip("BCD", self.tire, (base.B, base.C, base.D)):
            if not ref / TIRE_FACTOR <= value <= ref * TIRE_FACTOR:
                raise ValueError(f"tire: {name} = {value:g} is not within a factor {TIRE_FACTOR:g} of the base tire's "
                                 f"{ref:g} ({ref / TIRE_FACTOR:.4g}..{ref * TIRE_FACTOR:.4g})")

    def load_track(self) -> Track:
        return Track.paper() if self.track is None else Track.from_orca_json(self.track)

    def plant_tires(self, params=PAPER_PARAMS) -> TirePair:
        rear = PacejkaTire(*self.tire)
        return TirePair(front_from_rear(rear, params), rear)

    def grip_schedule(self) -> GripSchedule | None:
        return None if self.grip_change is None else GripSchedule(self.grip_change, GRIP_START, GRIP_END)

    def blr_change_test(self) -> ChangeTest | None:
        """The tire BLR's change test: over ``change_window`` samples at the given false-alarm
        probability, by default ``CHANGE_ALARM`` under a grip change and none otherwise."""
        p = self.change_alarm
        if p is None:
            p = CHANGE_ALARM if self.grip_change is not None else 0.0
        return ChangeTest(self.change_window, float(p)) if p > 0.0 else None

    def check_track(self, track: Track) -> None:
        """Refuse (ValueError) a track on which the band leaves no room: its narrowest half width must
        exceed the distance the band keeps from each edge, with the RTI's tightening."""
        s = self.mpcc
        keep = s.edge_distance(track) + s.rti.band_tightening
        narrowest = track.narrowest_half_width()
        if keep >= narrowest:
            raise ValueError(f"the band leaves no room on track {track.name}: its narrowest half width is "
                             f"{narrowest:.4f} m, the band keeps {keep:.4f} m from each edge")

    def describe_mpcc(self, track: Track | None = None) -> dict:
        """The MPCC configuration as recorded in results (JSON-able): the settings, and the distance
        from each edge the band keeps on ``track`` (by default :meth:`load_track`)."""
        track = self.load_track() if track is None else track
        s = self.mpcc
        return {"mpcc": s.to_dict(), "solver": s.solver, "horizon": int(s.horizon), "qp_solver": s.rti.qp_solver,
                "model_backend": s.model_backend, "rti_iterations": int(s.rti.iterations) if s.is_rti else None,
                "rti_extra_iterations": int(s.rti.extra_iterations) if s.is_rti else None,
                "band_tightening_m": float(s.rti.band_tightening) if s.is_rti else None,
                "slip_max_rad": s.bounds.slip_max, "cautious": float(s.cautious), "band_m": s.band,
                "margin_m": float(s.edge_distance(track)), "v_max": float(s.bounds.v_max)}
