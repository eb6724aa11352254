"""Soak: vehicle-twin, ecu-sim and vehicle-ctrl run as processes on a real bus for --minutes.

Measures on the bus (a logger process): the CONTROL_CMD period (p50, p99
|period - 20 ms|, max, share of gaps over 2 periods); from the controller's
recording: decision deadline misses, ticks, the age of the newest ego state
and twin message at each decision (and the newest ego frame's age from its
kernel receive stamp, which sees the wait in the socket); from /proc: the controller's RSS every
5 s (growth overall and over the second half, after warm-up). Prints JSON.
Needs vcan0, or root for the private network namespace (udp_multicast),
like the HIL tests. The machine's own
wake-up latency (a 10 ms sleep loop at a real-time priority above the
controller's, for the whole run) is measured in the same run as the
baseline the bus figures should be read against; each bus gap is checked
against it (`gaps_during_machine_stalls`: gaps while the probe, too, was
not run for over 20 ms; `gaps_during_or_just_after_machine_stalls` also
counts the gaps that begin within 100 ms after such a stall, while the
loop catches up on what queued during it). With --keep, the probe's
sleeps are saved as probe.csv beside the bus log and the recording.
Where `cyclictest` (rt-tests) is installed, it runs for the whole soak at
the loop's priority and period, and the command period's p99 error is
reported as a ratio to cyclictest's p99 wake-up latency
(`period_p99_error_to_cyclictest_p99`): the loop's own jitter against what
this machine gives any real-time thread. The target is <= 1.5.

    .venv/bin/python -m bench.soak --minutes 1
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from vehicle_ctrl.harness.hil import DEADLINE_TOLERANCE, Hil, close_transport, open_transport
from vehicle_ctrl.runtime.recorder import read_events
from vehicle_ctrl.runtime.service import prepare

from ._common import emit


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def rss_summary(rss: list[tuple[float, int]]) -> dict:
    """Start, end and growth of the RSS, and the growth over the second half of the run (after warm-up)."""
    half = rss[-1][0] / 2
    second = [kib for t, kib in rss if t >= half]
    return {
        "start": rss[0][1],
        "end": rss[-1][1],
        "growth": rss[-1][1] - rss[0][1],
        "growth_second_half": second[-1] - second[0],
        "samples": len(rss),
    }


# Above the controller's SCHED_FIFO 50: the probe waits for nothing on this machine but the kernel and the VM
PROBE_PRIORITY = 60
STALL_S = 0.02  # a 10 ms sleep that took over 20 ms: the machine did not run a real-time thread for 10 ms or more


def sleep_latency(seconds: float, out: list[tuple[float, float]], cpu: int | None = None) -> None:
    """(wall-clock start, duration) of 10 ms sleeps for `seconds`, at real-time priority where permitted.

    At SCHED_FIFO above the controller's, no process of this machine can
    delay the probe; a long sleep is then the kernel or the hypervisor not
    running it, and a bus gap at the same time is the machine's, not the loop's.
    On `cpu` (this thread only), the one the loop is pinned to, it sees that
    CPU's stalls and no other's.
    """
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})  # 0: the calling thread
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PROBE_PRIORITY))  # this thread only
    except (PermissionError, OSError):
        pass
    t, wall = time.monotonic(), time.time()
    end = t + seconds
    while t < end:
        time.sleep(0.01)
        n = time.monotonic()
        out.append((wall, n - t))
        t, wall = n, time.time()


LOOP_PRIORITY = 50  # the HIL config's [loop] sched_fifo_priority


def start_cyclictest(seconds: float, folder: Path, cpu: int | None) -> subprocess.Popen | None:
    """cyclictest at the loop's priority and 20 ms period for `seconds`, writing its JSON into `folder`; None if not
    installed.
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    cmd = [
        exe,
        "-q",
        "-D",
        f"{int(seconds)}",
        "-p",
        str(LOOP_PRIORITY),
        "-i",
        "20000",
        "-t",
        "1",
        "-h",
        "1000000",
        "--histfile",
        str(folder / "cyclictest_hist.txt"),
        "--json",
        str(folder / "cyclictest.json"),
    ]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def cyclictest_summary(proc: subprocess.Popen | None, folder: Path) -> dict | None:
    """p50, p99 and max wake-up latency (ms) from cyclictest's histogram, or None."""
    if proc is None:
        return None
    _, err = proc.communicate(timeout=60)
    path = folder / "cyclictest.json"
    if proc.returncode != 0 or not path.exists():
        return {"error": err.strip()[-300:] or f"exit {proc.returncode}"}
    thread = json.loads(path.read_text())["thread"]["0"]
    lat_us = np.repeat([int(k) for k in thread["histogram"]], list(thread["histogram"].values()))
    return {
        "p50": float(np.median(lat_us) / 1e3),
        "p99": float(np.percentile(lat_us, 99) / 1e3),
        "max": thread["max"] / 1e3,
        "cycles": thread["cycles"],
        "priority": f"SCHED_FIFO {LOOP_PRIORITY}",
        "interval_ms": 20,
    }


AFTERMATH_S = 0.1  # after a stall the loop first drains the frames and messages that queued up during it


def gaps_in_stalls(
    stamps: np.ndarray, probe: list[tuple[float, float]], gap_s: float = 0.04, aftermath_s: float = 0.0
) -> tuple[int, int]:
    """(bus gaps over `gap_s`, those that overlap a probe sleep longer than STALL_S, or follow one within
    `aftermath_s`)."""
    stalls = [(w, w + d + aftermath_s) for w, d in probe if d > STALL_S]
    gaps = [(a, b) for a, b in zip(stamps[:-1], stamps[1:]) if b - a > gap_s]
    explained = sum(any(lo < b and hi > a for lo, hi in stalls) for a, b in gaps)
    return len(gaps), explained


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument(
        "--keep",
        help="keep the run folder here (logs, recording, the probe's sleeps as probe.csv) instead of a temporary one",
    )
    ap.add_argument(
        "--send-offset",
        type=float,
        default=None,
        help="the controller's [loop] send_offset in s (default: its own; 0 sends each tick as soon as it is computed)",
    )
    ap.add_argument(
        "--monitor-backend",
        choices=("trace", "compile"),
        default=None,
        help="the controller's [monitor] backend (default: the HIL config's, trace; the car config uses compile)",
    )
    ap.add_argument(
        "--loop-cpu",
        type=int,
        default=None,
        help="pin the controller ([loop] cpu_affinity) and the probe to this CPU, the other processes to the rest "
        "(default: no pinning), so that the probe sees the stalls of the loop's CPU",
    )
    ap.add_argument(
        "--policy-backend",
        choices=("torchscript", "compile"),
        default=None,
        help="the controller's [policy] backend (default: the HIL config's, torchscript; the car config uses compile)",
    )
    return ap.parse_args()


@dataclass
class Soak:
    """What one soak drive left: the HIL drive, the probe's sleeps, the controller's memory, cyclictest's figures."""

    drive: object  # Hil.stop()'s drive
    probe: list[tuple[float, float]]  # (wall s, sleep s)
    rss: list[tuple[float, int]]  # (s since start, KiB), every 5 s: warm-up growth and a later slope tell apart
    machine: dict | None


def soak(args: argparse.Namespace, transport, folder: Path) -> Soak:
    """Random traffic; the ego drives the straight route, then stands still once the route is complete."""
    seconds = args.minutes * 60.0
    loop_cpus = (args.loop_cpu,) if args.loop_cpu is not None else ()
    hil = Hil(transport, folder, 45000 + os.getpid() % 10000, loop_cpus=loop_cpus)
    hil.write_configs(
        None,
        "straight",
        1,
        [(1.0, "mode_on")],
        send_offset=args.send_offset,
        monitor_backend=args.monitor_backend,
        policy_backend=args.policy_backend,
    )
    if "compile" in (args.monitor_backend, args.policy_backend) and prepare(str(folder / "ctrl.toml")) != 0:
        sys.exit("soak: a compiled graph could not be built (see the warning above)")
    try:
        hil.start()
        pid = hil.procs["ctrl"].pid
        time.sleep(5.0)  # past start-up and engagement
        probe: list[tuple[float, float]] = []
        threading.Thread(target=sleep_latency, args=(seconds, probe, args.loop_cpu), daemon=True).start()
        cyclic = start_cyclictest(seconds, folder, args.loop_cpu)
        rss = []
        t_start = time.monotonic()
        while (elapsed := time.monotonic() - t_start) < seconds:
            rss.append((elapsed, rss_kib(pid)))
            time.sleep(min(5.0, seconds - elapsed))
        rss.append((time.monotonic() - t_start, rss_kib(pid)))
        drive = hil.stop()
    finally:
        hil.kill_all()
    return Soak(drive, probe, rss, cyclictest_summary(cyclic, folder))


def p50_p99(values) -> dict:
    return {"p50": float(np.median(values)), "p99": float(np.percentile(values, 99))}


def summary(args: argparse.Namespace, transport, run: Soak, folder: Path) -> dict:
    """The JSON of the benchmark from one drive's bus log, recording and probes."""
    frames = [m for m in can.LogReader(str(run.drive.bus_log)) if m.arbitration_id == 0x200]
    stamps = np.array([m.timestamp for m in frames])
    periods = np.diff(stamps)
    events = list(read_events(run.drive.recording()))
    decisions = [e for e in events if e["k"] == "decision"]
    if not decisions:
        sys.exit(f"soak: the controller made no decision; see {folder}/*.stderr\n{run.drive.twin_stderr[-1500:]}")
    ticks = [e for e in events if e["k"] == "tick"]
    lags = np.array([e["lag"] for e in ticks])
    decision_t = {d["t"] for d in decisions}
    frame_age = [e["ego_frame_age_ms"] for e in ticks if e["t"] in decision_t and "ego_frame_age_ms" in e]
    stop = next((e for e in events if e["k"] == "stop"), {})
    probe = np.array([d for _, d in run.probe])
    n_gaps, in_stalls = gaps_in_stalls(stamps, run.probe)
    after_stalls = gaps_in_stalls(stamps, run.probe, aftermath_s=AFTERMATH_S)[1]
    if args.keep:  # for lining each gap up with the probe and the controller's tick records
        np.savetxt(folder / "probe.csv", np.array(run.probe), delimiter=",", header="wall_s,sleep_s", fmt="%.6f")
    p99_error_ms = float(np.percentile(np.abs(periods - 0.02), 99) * 1e3)
    machine = run.machine
    return {
        "benchmark": "soak",
        "minutes": args.minutes,
        "transport": transport.name,
        "cyclictest_ms": machine,
        "period_p99_error_to_cyclictest_p99": p99_error_ms / machine["p99"] if machine and "p99" in machine else None,
        "command_frames": len(frames),
        "period_ms": {
            "p50": float(np.median(periods) * 1e3),
            "mean": float(periods.mean() * 1e3),
            "p99_abs_dev": p99_error_ms,
            "max": float(periods.max() * 1e3),
        },
        "gaps_over_2_periods": n_gaps,
        "gap_share": float((periods > 0.04).mean()),
        "gaps_during_machine_stalls": in_stalls,
        "gaps_during_or_just_after_machine_stalls": after_stalls,
        "loop_cpu": args.loop_cpu,
        "send_offset_s": args.send_offset,
        "send_slot_misses": stop.get("slot_misses"),
        "monitor_backend": args.monitor_backend or "trace",
        "policy_backend": args.policy_backend or "torchscript",
        "deadline_misses": int((lags > DEADLINE_TOLERANCE).sum()),
        "tick_lag_ms": p50_p99(lags * 1e3),
        "decisions": len(decisions),
        "ego_frame_age_ms": {**p50_p99(frame_age), "n": len(frame_age)} if frame_age else None,
        "ego_age_ms": p50_p99([d["ego_age_ms"] for d in decisions]),
        "traffic_age_ms": p50_p99([d["traffic_age_ms"] for d in decisions]),
        "decision_compute_ms": p50_p99([d["compute_ms"] for d in decisions]),
        "controller_rss_kib": rss_summary(run.rss),
        "machine_sleep_10ms_latency_ms": {
            **p50_p99(probe * 1e3),
            "max": float(probe.max() * 1e3),
            "stalls_over_20ms": int((probe > STALL_S).sum()),
            "priority": f"SCHED_FIFO {PROBE_PRIORITY}" if os.geteuid() == 0 else "normal",
        },
        "ecu": run.drive.ecu_summary.get("ecu", {}),
    }


def main() -> None:
    args = parse_args()
    transport = open_transport()
    if transport is None:
        sys.exit("soak: no transport (needs vcan0, or root for a network namespace)")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(args.keep or tmp)
            folder.mkdir(parents=True, exist_ok=True)
            emit(summary(args, transport, soak(args, transport, folder), folder))
    finally:
        close_transport(transport)


if __name__ == "__main__":
    main()
