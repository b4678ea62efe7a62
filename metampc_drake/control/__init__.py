"""The MPCs as Drake MathematicalPrograms: the mountain car's
(:mod:`~metampc_drake.control.mountain_car_mpc`), the race car's MPCC
(:mod:`~metampc_drake.control.mpcc`), the QPs in stage form and their solvers
(:mod:`~metampc_drake.control.qp`), and what a solve returns (:mod:`~metampc_drake.control.solution`)."""
