"""Twin lock-step throughput: steps/s including encode, ZeroMQ REQ/REP round trip and decode.

Starts `vehicle-twin` in lock-step mode as its own process with random traffic
tuned to about 40 vehicles, sends an ego pose with every request, and times
the round trips. Prints JSON: steps_per_s (median of runs), vehicles, rtt.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zmq

from vehicle_ctrl.twin_link import schema

from ._common import emit, median_spread, percentiles_ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument(
        "--flow", type=float, default=150.0, help="vehicles/hour per O-D pair (150 gives about 40 vehicles)"
    )
    args = ap.parse_args()
    port = 30000 + os.getpid() % 20000
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "twin.toml"
        cfg.write_text(
            f'[twin]\nmode = "lockstep"\nlockstep_endpoint = "tcp://127.0.0.1:{port}"\nflow_vph = '
            f'{args.flow}\nwarmup_s = 100.0\nlight = "cycle"\n'
        )
        proc = subprocess.Popen([sys.executable, "-m", "twin.service", "--config", str(cfg)], stderr=subprocess.DEVNULL)
        ctx = zmq.Context()
        req = ctx.socket(zmq.REQ)
        req.setsockopt(zmq.RCVTIMEO, 60000)
        req.connect(f"tcp://127.0.0.1:{port}")
        try:
            req.send(schema.encode_step(0, None))  # waits out start-up and the warm-up
            req.recv()
            seq = 0
            rates, rtts, vehicles = [], [], []
            for _ in range(args.runs):
                t_run = time.perf_counter()
                for _ in range(args.steps):
                    seq += 1
                    pose = schema.EgoPose(
                        seq, float(seq), 1.875, -60.0 + (seq % 400) * 0.1, math.pi / 2, 8.0, "left", 0
                    )
                    t0 = time.perf_counter()
                    req.send(schema.encode_step(seq, pose))
                    traffic = schema.decode_traffic(req.recv())
                    rtts.append(time.perf_counter() - t0)
                    vehicles.append(len(traffic.ids))
                rates.append(args.steps / (time.perf_counter() - t_run))
        finally:
            req.close(0)
            ctx.term()
            proc.terminate()
            proc.wait(30)
    emit(
        {
            "benchmark": "twin_lockstep",
            "steps_per_s": median_spread(rates)["median"],
            "steps_per_s_runs": median_spread(rates),
            "vehicles": sorted(vehicles)[len(vehicles) // 2],
            "round_trip": percentiles_ms(rtts),
            "target_steps_per_s": 500,
        }
    )


if __name__ == "__main__":
    main()
