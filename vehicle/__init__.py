"""The car side: supervisor, pure pursuit, the actor loop and its platforms (the
simulated car, the ROS 2 car).  Runs with numpy, numba, msgpack and zenoh; never torch
or rerun."""
