"""The MPCC variants that ``metampc bench`` compares (:mod:`metampc_drake.bench`), without
imports: the command line's help lists them before numpy is loaded (its thread limits come
first)."""

#: the MPCC solver variants of ``metampc bench``
SOLVERS = ("snopt", "snopt_full", "ipopt", "rti", "rti_absolute", "rti_tight", "casadi_ipopt")
#: ``Mpcc(rti_tightening=...)`` (m) of the bench's ``rti_tight``, also the value the help of
#: ``--rti-tightening`` suggests: the smallest measured that kept the ground-truth RTI within the
#: lean SNOPT's boundary violation (see benchmarks/README.md)
RTI_TIGHTENING = 0.0015
