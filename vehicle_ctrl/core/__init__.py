"""Pure, shared model of the task: geometry, paths, dynamics, predictor, observation, constraints, reward.

No I/O here: training, the runtime monitor and the simulated vehicle all use
these functions, so they agree by construction.
"""
