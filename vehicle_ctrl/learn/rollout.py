"""Rollout workers: each process owns one environment and a copy of the policy, and samples whole segments.

Gymnasium's AsyncVectorEnv exchanges every step with the main process (a
pipe round trip with pickled infos and two process wake-ups); on this
2-core VM that cost about a third of a step. Training needs only a segment
of `steps` interactions per environment and iteration, so each worker gets
the policy's weights once per iteration, samples its actions itself (from
its own seeded generator) and returns the segment in one message. The env
is the same `IntersectionEnv` with the same-step autoreset convention: on
the last step of an episode `next_obs` is that episode's final observation.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from dataclasses import dataclass

import numpy as np
import torch

from .env import MODEL_STATE_DIM, EnvConfig, IntersectionEnv, prepare_kernels
from .networks import GaussianPolicy, NumpyMean
from .shield import INTERVENTIONS

FIELDS = (
    ("obs", (41,)),
    ("actions", (2,)),
    ("logp", ()),
    ("rewards", ()),
    ("costs", ()),
    ("dones", ()),
    ("terminated", ()),
    ("model_states", (MODEL_STATE_DIM,)),
    ("next_obs", (41,)),
)


@dataclass(frozen=True)
class Episode:
    ret: float
    cost: float
    violation: float
    interventions: float  # decisions the training shield changed (0 without it)
    length: int
    outcome: str


class _Segments:
    """The worker side: one env, one policy copy, running episode sums carried across segments."""

    def __init__(self, config: EnvConfig, seed: int) -> None:
        torch.set_num_threads(1)
        self.env = IntersectionEnv(config)
        self.policy = GaussianPolicy()
        self.generator = torch.Generator().manual_seed(seed)
        self.obs, info = self.env.reset(seed=seed)
        self.model_state = info["model_state"]
        self.sums = np.zeros(4)  # return, cost, violation, shield interventions
        self.length = 0

    @torch.no_grad()
    def collect(self, state_dict: dict[str, np.ndarray], steps: int) -> tuple[dict[str, np.ndarray], list[Episode]]:
        """One segment. Per step only the mean is evaluated (in numpy, `NumpyMean`), the noise is drawn for the
        whole segment at once, and the log-probabilities come in one batch at the end (a Normal distribution
        object per step cost about a tenth of an env step)."""
        self.policy.load_state_dict({k: torch.from_numpy(v) for k, v in state_dict.items()})
        mean = NumpyMean(self.policy)
        # Seeded per worker
        noise = (self.policy.log_std.exp() * torch.randn((steps, 2), generator=self.generator)).numpy()
        buf = {k: np.zeros((steps,) + shape, dtype=np.float32) for k, shape in FIELDS}
        episodes = []
        for t in range(steps):
            act = mean(self.obs) + noise[t]
            buf["obs"][t], buf["actions"][t], buf["model_states"][t] = self.obs, act, self.model_state
            obs, reward, terminated, truncated, info = self.env.step(np.clip(act, -1.0, 1.0))
            done = terminated or truncated
            buf["rewards"][t], buf["costs"][t], buf["dones"][t], buf["terminated"][t] = (
                reward,
                info["cost"],
                done,
                terminated,
            )
            buf["next_obs"][t] = obs
            self.sums += (reward, info["cost"], info["violation"], info["monitor"] in INTERVENTIONS)
            self.length += 1
            if done:
                episodes.append(Episode(*map(float, self.sums), self.length, info["outcome"]))
                self.sums[:] = 0.0
                self.length = 0
                obs, info = self.env.reset()
            self.obs, self.model_state = obs, info["model_state"]
        buf["logp"][:] = self.policy.log_prob(torch.from_numpy(buf["obs"]), torch.from_numpy(buf["actions"])).numpy()
        return buf, episodes


def _serve(conn, config: EnvConfig, seed: int) -> None:
    try:
        segments = _Segments(config, seed)
        conn.send(("ready", None))
        while True:
            cmd, payload = conn.recv()
            if cmd == "close":
                break
            conn.send(("segment", segments.collect(*payload)))
    except Exception:  # the main process raises it with the worker's traceback
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


class RolloutWorkers:
    """n worker processes; `collect(policy, steps)` returns every worker's segment as [steps, n, ...] arrays."""

    def __init__(self, n: int, config: EnvConfig, seed: int) -> None:
        prepare_kernels(config)
        ctx = mp.get_context("spawn")  # each libsumo instance needs its own process
        self.conns, self.procs = [], []
        for i in range(n):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_serve, args=(child, config, seed + 7919 * i), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        for conn in self.conns:
            self._receive(conn, "ready")

    @property
    def num_envs(self) -> int:
        return len(self.conns)

    @staticmethod
    def _receive(conn, expected: str):
        kind, payload = conn.recv()
        if kind == "error":
            raise RuntimeError(f"rollout worker failed:\n{payload}")
        assert kind == expected, kind
        return payload

    def collect(self, policy: GaussianPolicy, steps: int) -> tuple[dict[str, np.ndarray], list[Episode]]:
        self.request(policy, steps)
        return self.gather()

    def request(self, policy: GaussianPolicy, steps: int) -> None:
        """Start every worker on a segment with the policy as it is now (sent at once: later updates do not reach
        it)."""
        # numpy copies: a tensor would go through torch's shared memory, and the update would change it in flight
        state = {k: v.detach().numpy().copy() for k, v in policy.state_dict().items()}
        for conn in self.conns:
            conn.send(("collect", (state, steps)))

    def gather(self) -> tuple[dict[str, np.ndarray], list[Episode]]:
        """Wait for the segments `request` started."""
        parts = [self._receive(conn, "segment") for conn in self.conns]
        buf = {k: np.stack([p[0][k] for p in parts], axis=1) for k, _ in FIELDS}
        return buf, [e for p in parts for e in p[1]]

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
