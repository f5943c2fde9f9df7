"""What the car and the laptop both need: tracks, the one vehicle model, observations,
message schemas, Zenoh keys and sessions, numpy policy inference, configuration.

Imports numpy, msgpack and zenoh only (numba compiles the hot loops); never torch or rerun.
"""
