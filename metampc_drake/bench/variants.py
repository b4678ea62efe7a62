"""The MPCC variants that ``metampc bench`` compares (:mod:`metampc_drake.bench.runner`), without
imports: the command line's help lists them before numpy is loaded (its thread limits come
first)."""

#: the MPCC solver variants of ``metampc bench``: the ground truth's, then the main job's controller
#: (``mmpc_*``: MMPC on the unseen tire)
SOLVERS = ("snopt", "snopt_full", "ipopt", "rti", "rti_tight", "rti_piqp", "rti_fast", "rti_riccati",
           "casadi_ipopt", "casadi_ipopt_warm", "casadi_rti", "mmpc_snopt", "mmpc_rti", "mmpc_rti_piqp", "mmpc_rti_fast",
           "mmpc_rti_riccati")
#: the variants solved by CasADi (skipped when casadi is not installed)
CASADI_SOLVERS = ("casadi_ipopt", "casadi_ipopt_warm", "casadi_rti")
#: the variants whose RTI QP goes to PIQP on the program's own arrays (skipped when piqp is not installed)
PIQP_SOLVERS = ("rti_piqp", "mmpc_rti_piqp", "rti_fast", "mmpc_rti_fast")
#: the variants whose RTI QP goes to the Riccati interior point (``qp_solver="riccati"``; numba)
RICCATI_SOLVERS = ("rti_riccati", "mmpc_rti_riccati")
#: the variants whose RTI linearization is compiled (``model_backend="numba"``; skipped without numba)
NUMBA_SOLVERS = ("rti_fast", "mmpc_rti_fast") + RICCATI_SOLVERS
#: the variants that race the main job's controller: ``metampc race``'s MMPC (shipped checkpoint)
#: on its unseen tire and horizon, with this solver
MAIN_JOB_SOLVERS = {"mmpc_snopt": "snopt", "mmpc_rti": "rti", "mmpc_rti_piqp": "rti", "mmpc_rti_fast": "rti",
                    "mmpc_rti_riccati": "rti"}
#: ``rti.band_tightening`` (m) of the bench's ``rti_tight``: the smallest measured that kept the
#: ground-truth RTI within the lean SNOPT's boundary violation over seeds 0..6 (measured at commit
#: 4575f6d, in that commit's benchmarks/README.md)
RTI_TIGHTENING = 0.0015
