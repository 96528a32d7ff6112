"""Host side of a run: the loops around the jitted programs, logs, checkpoints, devices.

Imports the core (config, agent, train, envs, ...) and never the command line.
"""
