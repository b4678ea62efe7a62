"""The MPCs as Drake MathematicalPrograms: the mountain car's
(:mod:`~metampc_drake.control.mountain_car_mpc`), the race car's MPCC
(:mod:`~metampc_drake.control.mpcc`) and what a solve returns (:mod:`~metampc_drake.control.solution`)."""
