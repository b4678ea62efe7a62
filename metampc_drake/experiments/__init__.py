"""Experiments on the diagrams: the mountain car's data and closed loop
(:mod:`~metampc_drake.experiments.mountain_car`), the race car's tire data
(:mod:`~metampc_drake.experiments.tires`), one race (:mod:`~metampc_drake.experiments.race`, set up by
:mod:`~metampc_drake.experiments.race_config`) and the Monte Carlo runner
(:mod:`~metampc_drake.experiments.evaluate`)."""
