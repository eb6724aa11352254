"""Which relevant-vehicle groups make the vehicle GCBF violations that no constant action avoids (JSON).

States are sampled by driving the shipped policy in the training set-up
(800 veh/h, 30 % non-yielding, conflicts, slow leaders); per state and
relevant-vehicle slot, the GCBF condition over m = 3 steps under the policy
and the least violation of the nine constant candidate actions of
`--feasibility-floor` (`gcbf_mbpo.FLOOR_CANDIDATES`), grouped by the
observation's vehicle groups of each route.

    .venv/bin/python -m bench.unavoidable_violations [--states 3000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from vehicle_ctrl.core.observation import RELEVANT_GROUPS, SLOTS_PER_GROUP
from vehicle_ctrl.learn import model
from vehicle_ctrl.learn.env import EnvConfig, IntersectionEnv
from vehicle_ctrl.learn.evaluate import policy_from
from vehicle_ctrl.learn.gcbf_mbpo import FLOOR_CANDIDATES, ModelBasedConfig

from ._common import emit

REPO = Path(__file__).resolve().parents[1]
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--states", type=int, default=3000)
ap.add_argument("--policy", default=str(REPO / "models" / "gcbf_mbpo"))
args = ap.parse_args()
torch.set_num_threads(2)
act, policy_name = policy_from(args.policy)
env = IntersectionEnv(EnvConfig(non_yielding=0.3, conflicts=0.5, slow_leaders=0.3, start_v=(0.0, 8.0), kernels="trace"))
states, moves = [], []
obs, info = env.reset(seed=5)
while len(states) < args.states:
    states.append(info["model_state"])
    moves.append(env.route[0])
    a = act(torch.from_numpy(obs).unsqueeze(0))[0].detach().numpy()
    obs, r, term, trunc, info = env.step(a)
    if term or trunc:
        obs, info = env.reset()
env.close()
ms = torch.tensor(np.stack(states), dtype=torch.float32)
cfg = ModelBasedConfig()


def per_slot(r: model.Rollout) -> torch.Tensor:
    """[J]^+ of each relevant vehicle's worst centre pair: [B, 8]."""
    j = model.gcbf_constraints(r, cfg.alpha, cfg.m)[:, : model.N_VEHICLE_CONSTRAINTS]
    return torch.relu(j.reshape(j.shape[0], -1, 4).amax(-1))


with torch.no_grad():
    pol = per_slot(model.rollout(act, ms, cfg.m))
    floor = torch.stack(
        [per_slot(model.rollout(lambda o, a=a: a.expand(o.shape[0], 2), ms, cfg.m)) for a in FLOOR_CANDIDATES]
    ).amin(0)
violating = (pol > 0).any(-1)
unavoid = floor > 0
out = {
    "benchmark": "unavoidable_violations",
    "policy": policy_name,
    "alpha": cfg.alpha,
    "m": cfg.m,
    "states": len(states),
    "violating": int(violating.sum()),
    "unavoidable_any": int(unavoid.any(-1).sum()),
    "by_group": {},
}
for mv in ("left", "straight", "right"):
    sel = torch.tensor([m == mv for m in moves])
    for g, streams in enumerate(RELEVANT_GROUPS[mv]):
        cols = slice(g * SLOTS_PER_GROUP, (g + 1) * SLOTS_PER_GROUP)
        key = f"{mv}: " + " + ".join(f"{a}-{b}" for a, b in streams) + (" (own lane)" if g == 0 else "")
        out["by_group"][key] = {
            "states_of_route": int(sel.sum()),
            "violating": int((pol[sel][:, cols] > 0).any(-1).sum()),
            "unavoidable": int(unavoid[sel][:, cols].any(-1).sum()),
        }
emit(out)
