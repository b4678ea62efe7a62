"""The Drake LeafSystems: the plants (:mod:`~metampc_drake.systems.mountain_car`,
:mod:`~metampc_drake.systems.race_car`), the online estimators (:mod:`~metampc_drake.systems.blr_estimator`,
:mod:`~metampc_drake.systems.tire_estimator`), the MPC controller
(:mod:`~metampc_drake.systems.mpc_controller`) and the Meshcat view
(:mod:`~metampc_drake.systems.race_visualizer`)."""
