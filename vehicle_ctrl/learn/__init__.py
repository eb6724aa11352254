"""Training: the Gymnasium environment, trust-region machinery, GCBF-MBPO and its baselines.

Importing `vehicle_ctrl.learn.env` registers `vehicle_ctrl/Intersection-v0` (not this package: the
command line's parser imports it, and every command, the car's service included, would pay for
gymnasium). Nothing here is imported by the runtime on the car.
"""
