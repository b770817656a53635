"""Studies over many offline runs: the sweep engine, parameter grids, calibration, figures.

ROS-free; the unit of work is one offline closed loop (:func:`cip_ros.core.runner.
run_closed_loop`), run on every local core or, with a scheduler address, on a Dask cluster.
The engine maps any picklable function the same way (``Engine.run``): ``experiment``'s
graph runs go through it, one per core.
"""
