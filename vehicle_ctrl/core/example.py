"""The one example scene every graph is traced and compiled with: an ego at 5 m/s, a car 20 m ahead in its lane.

Tracing and export follow the tensors' shapes and dtypes, not their values, so one scene serves every graph.
"""

from __future__ import annotations

import math

import torch

EGO = (5.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2)  # v_x, v_y, r, x, y, phi
VEHICLE = (1.875, -20.0, 5.0, math.pi / 2)  # x, y, v, phi


def example_ego() -> torch.Tensor:
    """[6] float64."""
    return torch.tensor(EGO, dtype=torch.float64)


def example_vehicles(n: int) -> torch.Tensor:
    """[n, 4] float64: n copies of the car ahead."""
    return torch.tensor([VEHICLE] * n, dtype=torch.float64)
