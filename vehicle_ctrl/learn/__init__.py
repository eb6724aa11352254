"""Training: the Gymnasium environment, trust-region machinery, GCBF-MBPO and its baselines.

Importing this package registers `vehicle_ctrl/Intersection-v0`. Nothing here
is imported by the runtime on the car.
"""

import gymnasium as gym

ENV_ID = "vehicle_ctrl/Intersection-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="vehicle_ctrl.learn.env:IntersectionEnv")
