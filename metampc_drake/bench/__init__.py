"""``metampc bench`` (:mod:`.runner`), its variants (:mod:`.variants`, importable before numpy) and
the benchmark-only CasADi peers of the MPCC (:mod:`.casadi`, :mod:`.casadi_rti`)."""
