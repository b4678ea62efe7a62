"""The defaults of the main job, shared by the library and the command line.  No imports beyond
the standard library: the command line reads them before numpy loads."""

from __future__ import annotations

from importlib import util

#: the tire BLR's change test under a grip change (``change_test.ChangeTest``): the window of
#: normalized innovations (samples at 120 Hz) and the false-alarm probability per test (how they
#: were chosen: docs/results.md, "Grip change")
CHANGE_WINDOW = 6
CHANGE_ALARM = 1e-3
#: rear tire of the main job: the base tire (3.3204, 1.0617, 0.2055) with B, C, D each × 1.2
UNSEEN_TIRE = (3.9846, 1.274, 0.2466)
#: the MPCC solver of races and evaluations unless ``--solver`` says otherwise: the real-time
#: iteration, which keeps the 30 Hz period on the learned tire (SNOPT's warm solves do not:
#: benchmarks/README.md, issue 16)
RACE_SOLVER = "rti"
#: ``--qp-solver`` choices of the races' RTI: ``clarabel`` (through Drake), ``piqp`` (on the MPCC
#: program's own sparse arrays, no Drake round trip; ``pip install piqp``) or ``riccati`` (the same
#: arrays in stage form, a Riccati interior point; ``pip install numba``; docs/mpcc.md)
RTI_QP_SOLVERS = ("clarabel", "piqp", "riccati")
#: ``--model-backend`` choices: how the RTI linearization evaluates the prediction model, numpy or
#: numba (compiled; ``pip install numba``; docs/mpcc.md)
MODEL_BACKENDS = ("numpy", "numba")
#: m, the races' band: every controller's MPCC and the reference's keep the car's centre within
#: RACE_BAND of the centre line (at the track's narrowest; at least the MPCC's 0.03 m margin from
#: each edge), as Liniger's ORCA MPCC does (R_in = R_out = 0.14 m); the paper's ground-truth lap
#: peaks at 0.138–0.148 m (docs/results.md, "The paper's set-up, inferred")
RACE_BAND = 0.14
#: m/s, the races' speed bound on v_x and v_θ: Liniger's ORCA MPCC's bound on v_x
RACE_V_MAX = 3.5
#: rad, the races' slip-angle bound |s_f|, |s_r| ≤ SLIP_MAX in the MPCC (soft): the slips the
#: meta-training data cover and the tire model is trusted on (docs/results.md, "Fidelity")
SLIP_MAX = 0.4
#: QPs per control step of the races' real-time iteration (the second re-linearizes about the first's
#: plan: one QP cannot follow the jump of the tire weights at a grip change; docs/results.md)
RTI_ITERATIONS = 2
#: extra QPs of the races' real-time iteration while a step's plan breaks the nonlinear dynamics by
#: more than ``RtiOptions.max_residual`` (the SQP continued instead of a failed step; after a
#: reset of the tire estimate at a grip change: docs/results.md, "The paper's set-up, inferred")
RTI_EXTRA_ITERATIONS = 2


def race_backends(solver: str) -> tuple[str, str]:
    """The (QP solver, model backend) of a race's MPCC that does not name them: for the RTI, the
    Riccati interior point and the compiled model where numba is installed (the ``fast`` extra; the
    fastest pair: docs/mpcc.md, "QP solvers"), else PIQP where it is, else Clarabel, with numpy; for
    the NLP, Clarabel and numpy."""
    if solver != "rti":
        return "clarabel", "numpy"
    numba = bool(util.find_spec("numba"))
    qp = "riccati" if numba else "piqp" if util.find_spec("piqp") else "clarabel"
    return qp, "numba" if numba else "numpy"
