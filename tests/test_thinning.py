"""Thinned copies of sampled states are states of a lighter world, laid out as the env lays them out."""

import numpy as np
import torch

from vehicle_ctrl.core.observation import TrafficArrays, select_relevant
from vehicle_ctrl.learn.env import EnvConfig, IntersectionEnv, split_model_state
from vehicle_ctrl.learn.thinning import padding_of, thinned


def _crowded_states(n_states: int = 3) -> list[tuple[np.ndarray, TrafficArrays, str]]:
    """(model_state, the world's traffic, ego movement) at steps with at least four observed vehicles."""
    env = IntersectionEnv(EnvConfig(flow_vph=800.0, warmup_s=30.0, kernels="trace"))
    found = []
    try:
        for seed, route in ((5, ("left", 0)), (6, ("straight", 1)), (7, ("right", 2))):
            _, info = env.reset(seed=seed, options={"route": route})
            for _ in range(60):
                ms = info["model_state"]
                pad = padding_of(torch.from_numpy(ms)[None])[0][0].numpy()
                if (split_model_state(torch.from_numpy(ms))[2].numpy() != pad).any(-1).sum() >= 4:
                    found.append((ms, env.traffic, route[0]))
                    break
                _, _, terminated, truncated, info = env.step(np.array([0.0, -0.5], dtype=np.float32))
                if terminated or truncated:
                    break
            if len(found) == n_states:
                break
    finally:
        env.close()
    assert len(found) == n_states
    return found


def test_a_thinned_state_is_what_the_env_observes_with_only_the_kept_vehicles_on_the_road():
    generator = torch.Generator().manual_seed(0)
    dropped = 0
    for ms, traffic, movement in _crowded_states():
        copies = thinned(torch.from_numpy(ms)[None].repeat(32, 1), generator)
        _, _, veh, _ = split_model_state(torch.from_numpy(ms))
        for copy in copies:
            ego, _, kept, _ = split_model_state(copy)
            assert torch.equal(ego, torch.from_numpy(ms[:6]))
            pad = padding_of(copy[None])[0][0]
            real = (kept != pad).any(-1)
            dropped += int((veh != pad).any(-1).sum() - real.sum())
            # The same vehicles on an otherwise empty road: select_relevant lays them out as the copy does.
            xy = np.stack([traffic.x, traffic.y], -1)
            rows = [int(np.argmin(np.abs(xy - k[:2].numpy()).sum(-1))) for k in kept[real]]
            lighter = TrafficArrays(*(np.asarray(a)[rows] for a in vars(traffic).values()))
            want_veh, want_routes, _ = select_relevant(float(ms[3]), float(ms[4]), movement, lighter)
            got = split_model_state(copy)
            assert np.allclose(got[2].numpy(), want_veh, atol=1e-4)
            assert np.allclose(got[3].numpy(), want_routes)
    assert dropped > 0  # vehicles were removed, not only copied


def test_thinning_keeps_the_dtype_and_is_seeded():
    ms = torch.from_numpy(_crowded_states(1)[0][0])[None].repeat(16, 1)
    a = thinned(ms, torch.Generator().manual_seed(3))
    b = thinned(ms, torch.Generator().manual_seed(3))
    assert a.dtype == ms.dtype and torch.equal(a, b) and a.shape == ms.shape
