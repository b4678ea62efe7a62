"""Settings that say what they accept (:mod:`.fields`) and their TOML form (:mod:`.toml`).  Each
setting is declared once, with its default, where it is used (the MPCC's in
:mod:`metampc_drake.control.mpcc.settings`, a race's in :mod:`metampc_drake.experiments.race_config`,
an evaluation's in :mod:`metampc_drake.experiments.evaluation_config`)."""
