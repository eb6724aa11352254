"""Lighter-traffic copies of sampled states: the same ego, each observed vehicle kept or removed at random.

Dense sampled traffic rarely shows the ego an empty or a light road, so what
the policy does there is left to how the network generalises from crowded
states. The model can roll out any state, so the update also sees copies of
its sampled states with part of the traffic taken away (docs/decisions/gcbf-update.md).
A copy is a state the env could have produced: in each group the kept
vehicles fill the slots nearest first and the empty slots hold the group's
padding vehicle, as `observation.select_relevant` fills them.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import torch

from ..core.observation import N_RELEVANT, SLOTS_PER_GROUP, padding
from ..core.paths import reference_paths
from .env import split_model_state


@cache
def _padding() -> tuple[torch.Tensor, torch.Tensor]:
    """The padding vehicles [9, 8, 4] and their routes [9, 8, 2] of each reference path, by path index."""
    vehicles, routes = zip(*(padding(path.movement) for path in reference_paths()))
    return torch.from_numpy(np.stack(vehicles)), torch.from_numpy(np.stack(routes))


def padding_of(model_states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The padding vehicles [B, 8, 4] and routes [B, 8, 2] of each state's reference path."""
    vehicles, routes = _padding()
    path = split_model_state(model_states)[1]
    return vehicles.to(model_states.dtype)[path], routes.to(model_states.dtype)[path]


def thinned(model_states: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """A copy of each state [B, D] with each real vehicle removed with that state's probability, drawn in [0, 1]."""
    ego, path, veh, routes = split_model_state(model_states)
    pad_veh, pad_routes = padding_of(model_states)
    real = (veh != pad_veh).any(-1)  # [B, 8]
    n = model_states.shape[0]
    drop_p = torch.rand(n, 1, generator=generator, dtype=model_states.dtype)
    keep = real & (torch.rand(n, N_RELEVANT, generator=generator, dtype=model_states.dtype) >= drop_p)
    # Within each group the kept vehicles move to the front (they are nearest first already), padding after.
    groups = N_RELEVANT // SLOTS_PER_GROUP
    order = (~keep).reshape(n, groups, SLOTS_PER_GROUP).to(torch.int8).argsort(dim=-1, stable=True)
    source = (order + torch.arange(groups).unsqueeze(-1) * SLOTS_PER_GROUP).reshape(n, N_RELEVANT)
    moved_keep = keep.gather(1, source)
    new_veh = torch.where(moved_keep.unsqueeze(-1), veh.gather(1, source.unsqueeze(-1).expand(-1, -1, 4)), pad_veh)
    new_routes = torch.where(
        moved_keep.unsqueeze(-1), routes.gather(1, source.unsqueeze(-1).expand(-1, -1, 2)), pad_routes
    )
    return torch.cat(
        [ego, path.unsqueeze(-1).to(model_states.dtype), new_veh.reshape(n, -1), new_routes.reshape(n, -1)], dim=-1
    )
