"""The `viable` command line: parses arguments and hands each command to the package
that does the work (shared, kernels, vehicle, learner).

Importing it also registers the Gymnasium envs when gymnasium is installed (the `gym`
extra): `viable/F1Tenth-v0`, the bare simulated car, and `viable/F1TenthSupervised-v0`,
the car under the map's default kernel (docs/gymnasium.md)."""

try:
    import gymnasium as _gymnasium
except ImportError:             # the car and the plain install have no gymnasium: nothing to register
    _gymnasium = None

if _gymnasium is not None and "viable/F1Tenth-v0" not in _gymnasium.registry:
    _gymnasium.register("viable/F1Tenth-v0", entry_point="vehicle.sim.gym_env:F1TenthEnv")
    _gymnasium.register("viable/F1TenthSupervised-v0", entry_point="vehicle.sim.supervised_env:make_supervised_env")
