"""Decision compute on the hot path: validated inputs -> observation -> policy -> monitor -> limiters -> encoded frame.

Variants measured side by side in one process: the shipped policy
(models/gcbf_mbpo, TorchScript, what the runtime loads) with and without
the GCBF monitor; with the monitor compiled, and with the monitor and the
policy step both compiled (the car config's; --no-compile skips both); an untrained
MLP of the same shape as TorchScript and eager (the TorchScript ratio); the
rule-based baseline. In that scene the policy's action passes the monitor
(the common case: one small graph); the `*_replacing` variants put a
vehicle standing 15 m ahead, so that every decision is replaced (the grid
graph too). They drive the rule-based tracker, whose speed keeping asks for
more than the monitor passes there: the trained policy already brakes.
Each variant names the verdict its scene must get; the benchmark stops with
an error when a variant gets another (its figures would measure another path).
Each variant reports the monitor verdicts it got, and `first_ms`: its
first three decisions right after start-up (the monitor's warm-up must
have run its graphs' JIT optimisation by then, not the loop's first
intervention).
Each figure: median over --runs runs of --n decisions (p50 / p99 / max per
run), with the spread across runs.
Targets (issue): p50 <= 0.3 ms, p99 <= 1 ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from vehicle_ctrl.can import vehicle
from vehicle_ctrl.can.codec import CanCodec
from vehicle_ctrl.can.parser import GEAR_DRIVE
from vehicle_ctrl.can.tx import Packer
from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.learn.networks import DeployedPolicy, GaussianPolicy
from vehicle_ctrl.policy.format import LoadedPolicy, load_policy, save_policy
from vehicle_ctrl.runtime.config import ControllerConfig, MonitorSection, PolicySection, RouteSection
from vehicle_ctrl.runtime.controller import Controller
from vehicle_ctrl.twin_link import schema

from ._common import emit, median_spread, percentiles_ms

REPO = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class _V:
    id: str
    x: float
    y: float
    v: float
    phi: float
    length: float = 4.8
    width: float = 2.0
    approach: str = "north"
    movement: str = "straight"


def traffic(n: int = 20, blocker: bool = False) -> schema.Traffic:
    """n seeded vehicles around the junction; `blocker`: one of them stands 15 m ahead of the ego (every decision is
    replaced).
    """
    rng = np.random.default_rng(0)
    vehicles = [
        _V(
            f"v{i}",
            float(rng.uniform(-40, 40)),
            float(rng.uniform(-40, 40)),
            float(rng.uniform(0, 10)),
            float(rng.uniform(-3, 3)),
            approach=("south", "east", "north", "west")[i % 4],
            movement=("left", "straight", "right")[i % 3],
        )
        for i in range(n)
    ]
    if blocker:
        vehicles[0] = _V("blocker", 1.875, -30.0, 0.0, math.pi / 2, approach="south", movement="left")
    return schema.decode_traffic(schema.encode_traffic(1, 0.0, 0.0, True, "", {"south": "green"}, vehicles))


def make_controller(
    policy: LoadedPolicy,
    monitor: bool,
    backend: str = "trace",
    policy_backend: str = "torchscript",
    blocker: bool = False,
) -> tuple[Controller, float]:
    codec = CanCodec()
    cfg = ControllerConfig(
        route=RouteSection("left", 0),
        monitor=MonitorSection(enabled=monitor, backend=backend),
        policy=PolicySection(backend=policy_backend),
    )
    c = Controller(cfg, policy, codec)
    packer = Packer(codec)
    for k in range(5):
        t = k * 0.01
        for name, values in (
            vehicle.ego_motion(7.0, 0.0, 0.0, 0.0),
            vehicle.ego_pose(1.875, -45.0, math.pi / 2),
            vehicle.vehicle_status(0.0, True, False, False, False, GEAR_DRIVE),
        ):
            c.on_can(t, *packer.pack(name, values))
    c.on_traffic(traffic(blocker=blocker), 0.04)
    return c, 0.045


def run(controller: Controller, t: float, n: int, verdicts: Counter | None = None) -> dict:
    packer = Packer(controller.reader.parser.codec)
    ego = controller.reader.ego_state(t)
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        cmd = controller.decide(t, ego, True).command
        packer.pack(*vehicle.control_cmd(cmd.steer, cmd.accel, True))
        samples.append(time.perf_counter() - t0)
        if verdicts is not None:
            verdicts[controller.last_verdict] += 1
    return percentiles_ms(samples)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument(
        "--no-compile",
        action="store_true",
        help="skip the compiled variants (the car config's; a first run builds their packages, about 1 min)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        mlp_pt = save_policy(
            DeployedPolicy(GaussianPolicy()),
            Path(tmp) / "mlp",
            name="mlp_2x256",
            algorithm="untrained (timing only)",
            alpha=0.3,
            m=3,
            scaling=SIM_ACTION_SCALING,
        )
        scripted = load_policy(mlp_pt)
        eager = load_policy(mlp_pt)
        eager.module = DeployedPolicy(GaussianPolicy()).eval()
        shipped = load_policy(REPO / "models" / "gcbf_mbpo")
        baseline = load_policy(REPO / "models" / "tracker_baseline")
        variants = {  # policy, monitor on, monitor backend, policy backend, a vehicle standing ahead, verdict
            "shipped_monitor": (shipped, True, "trace", "torchscript", False, "passed"),
            "shipped_no_monitor": (shipped, False, "trace", "torchscript", False, "none"),
            "mlp_torchscript_no_monitor": (scripted, False, "trace", "torchscript", False, "none"),
            "mlp_eager_no_monitor": (eager, False, "trace", "torchscript", False, "none"),
            "baseline_monitor": (baseline, True, "trace", "torchscript", False, "passed"),
            "baseline_replacing": (baseline, True, "trace", "torchscript", True, "replaced"),
        }
        if not args.no_compile:
            variants["shipped_monitor_compile"] = (shipped, True, "compile", "torchscript", False, "passed")
            variants["shipped_compiled"] = (shipped, True, "compile", "compile", False, "passed")
            variants["baseline_compiled"] = (baseline, True, "compile", "compile", False, "passed")
            variants["baseline_compiled_replacing"] = (baseline, True, "compile", "compile", True, "replaced")
        out: dict = {"benchmark": "decision", "vehicles_in_traffic": 20, "target": {"p50_ms": 0.3, "p99_ms": 1.0}}
        for name, (pol, mon, backend, policy_backend, blocker, expected) in variants.items():
            c, t = make_controller(pol, mon, backend, policy_backend, blocker)
            first = [run(c, t, 1)["max_ms"] for _ in range(3)]
            run(c, t, 100)  # warm-up
            verdicts: Counter = Counter()
            res = [run(c, t, args.n, verdicts) for _ in range(args.runs)]
            out[name] = {k: median_spread([r[k] for r in res])["median"] for k in ("p50_ms", "p99_ms", "max_ms")}
            out[name]["p50_runs"] = median_spread([r["p50_ms"] for r in res])
            out[name]["verdicts"] = dict(verdicts)
            if set(verdicts) != {expected}:
                sys.exit(
                    f"bench.decision: {name} got the verdicts {dict(verdicts)}, its scene is for {expected!r} only"
                )
            out[name]["first_ms"] = first
        out["monitor_share_of_p50"] = 1 - out["shipped_no_monitor"]["p50_ms"] / out["shipped_monitor"]["p50_ms"]
        out["baseline_replacing_first_vs_p50_ratio"] = (
            max(out["baseline_replacing"]["first_ms"]) / out["baseline_replacing"]["p50_ms"]
        )
        out["torchscript_vs_eager_p50_ratio"] = (
            out["mlp_torchscript_no_monitor"]["p50_ms"] / out["mlp_eager_no_monitor"]["p50_ms"]
        )
        if not args.no_compile:
            out["monitor_compile_vs_trace_p50_ratio"] = (
                out["shipped_monitor_compile"]["p50_ms"] / out["shipped_monitor"]["p50_ms"]
            )
            out["policy_step_compile_vs_torchscript_p50_ratio"] = (
                out["shipped_compiled"]["p50_ms"] / out["shipped_monitor_compile"]["p50_ms"]
            )
            out["replacing_vs_passing_p50_ratio"] = (
                out["baseline_compiled_replacing"]["p50_ms"] / out["baseline_compiled"]["p50_ms"]
            )
    emit(out)


if __name__ == "__main__":
    main()
