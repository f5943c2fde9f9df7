"""The `viable` command line: parses arguments and hands each command to the package
that does the work (shared, kernels, vehicle, learner)."""
