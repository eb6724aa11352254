"""HIL harness: the twin, the simulated ECU and the controller as separate OS processes on a real bus.

Transport, in order of preference (DESIGN.md, "Transports in tests"):
1. `socketcan` on `vcan0` when the kernel has it;
2. python-can `udp_multicast` inside a private network namespace created
   here (loopback up, multicast on, 224.0.0.0/4 routed to lo), so no frame
   leaves the namespace; ZeroMQ over 127.0.0.1 inside it;
3. none: the HIL tests fail in CI (CI=true) and are skipped elsewhere.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..resources import shipped

REPO = Path(__file__).resolve().parents[2]
MULTICAST_GROUP = "239.74.163.2"
ROBUST_TIMEOUT_PERIODS = 25  # 250 ms at 100 Hz
DEADLINE_TOLERANCE = 0.3
COMMAND_TIMEOUT = 0.5
# The HIL drives check processes, timing and the bus, so they use the deterministic rule-based
# tracker, which drives away from standstill as the HIL ECU starts; the learned policy's
# behaviour is the case runs' subject (docs/shipped-policy.md).
HIL_POLICY = "models/tracker_baseline"


@dataclass
class Transport:
    name: str  # "socketcan vcan0" | "udp_multicast in netns NAME"
    interface: str
    channel: str
    netns: str = ""

    def wrap(self, cmd: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.netns, *cmd] if self.netns else cmd


def _run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


def open_transport() -> Transport | None:
    if Path("/sys/class/net/vcan0").exists():
        return Transport("socketcan vcan0", "socketcan", "vcan0")
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return None
    name = f"vctl-hil-{os.getpid()}"
    try:
        _run(["ip", "netns", "add", name])
        _run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"])
        _run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "multicast", "on"])
        _run(["ip", "netns", "exec", name, "ip", "route", "add", "224.0.0.0/4", "dev", "lo"])
    except (subprocess.CalledProcessError, OSError):
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
        return None
    return Transport(f"udp_multicast in private netns {name}", "udp_multicast", MULTICAST_GROUP, name)


def close_transport(t: Transport) -> None:
    if t.netns:
        subprocess.run(["ip", "netns", "del", t.netns], capture_output=True)


@dataclass
class Drive:
    """One HIL run: files it wrote and what the processes said."""

    folder: Path
    ecu_summary: dict = field(default_factory=dict)
    ctrl_returncode: int | None = None
    ctrl_stderr: str = ""
    twin_stderr: str = ""
    bus_log: Path | None = None

    def recording(self) -> Path:
        return next((self.folder / "rec").iterdir())


class Hil:
    """Starts and stops the processes of one drive."""

    def __init__(self, transport: Transport, folder: Path, port_base: int, loop_cpus: tuple[int, ...] = ()) -> None:
        """`loop_cpus`: the controller's `[loop] cpu_affinity`; the other processes then run on the
        remaining CPUs, as on a car PC with an isolated core for the loop (none: all share all)."""
        self.t = transport
        self.folder = folder
        self.ports = (port_base, port_base + 1)
        self.procs: dict[str, subprocess.Popen] = {}
        self.ecu_start: float | None = None
        self.loop_cpus = tuple(loop_cpus)
        self.helper_cpus = set(os.sched_getaffinity(0)) - set(loop_cpus) if loop_cpus else set()

    def _spawn(self, name: str, cmd: list[str]) -> None:
        log = open(self.folder / f"{name}.stderr", "w")
        if self.helper_cpus and name != "ctrl":  # the controller pins itself from its config
            cmd = ["taskset", "-c", ",".join(map(str, sorted(self.helper_cpus))), *cmd]
        self.procs[name] = subprocess.Popen(
            self.t.wrap(cmd),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )

    def write_configs(
        self,
        case_file: Path | None,
        route: str,
        lane: int,
        driver: list[tuple[float, str]],
        faults: list[tuple] = (),
        send_offset: float | None = None,
        monitor_backend: str | None = None,
        policy_backend: str | None = None,
        foxglove_port: int | None = None,
    ) -> None:
        """Configs for the three processes; without a case file the twin runs random traffic.

        `send_offset`: the controller's `[loop] send_offset`; `monitor_backend`,
        `policy_backend`: its `[monitor]` and `[policy] backend` (None: their defaults);
        `foxglove_port`: its live view on that port (in the transport's namespace).
        """
        f = self.folder
        can_section = f'[can]\ninterface = "{self.t.interface}"\nchannel = "{self.t.channel}"\n'
        # This VM stalls processes for 100-160 ms even when idle (tests/test_hil.py measures it);
        # the time limits below are widened for that, and the tests report what they measured. The defaults
        # (50 ms rx timeout, 50 ms deadline, 100 ms command timeout) are for the car PC.
        ctrl_can = can_section + f"timeout_periods = {ROBUST_TIMEOUT_PERIODS}\n"
        (f / "twin.toml").write_text(
            f'[twin]\nmode = "realtime"\ntraffic_endpoint = "tcp://127.0.0.1:{self.ports[0]}"\n'
            f'ego_endpoint = "tcp://127.0.0.1:{self.ports[1]}"\n'
            + (f'case = "{case_file}"\n' if case_file else "flow_vph = 200.0\nwarmup_s = 30.0\n")
        )
        (f / "ctrl.toml").write_text(
            ctrl_can + f'[twin]\ntraffic_endpoint = "tcp://127.0.0.1:{self.ports[0]}"\nego_endpoint = '
            f'"tcp://127.0.0.1:{self.ports[1]}"\n'
            f'[policy]\npath = "{shipped(HIL_POLICY)}"\n'
            + (f'backend = "{policy_backend}"\n' if policy_backend is not None else "")
            + f'[route]\nmovement = "{route}"\nexit_lane = {lane}\n[loop]\nsched_fifo_priority = '
            f"50\ndeadline_tolerance = {DEADLINE_TOLERANCE}\n"
            + (f"cpu_affinity = {list(self.loop_cpus)}\n" if self.loop_cpus else "")
            + (f"send_offset = {send_offset}\n" if send_offset is not None else "")
            + (f'[monitor]\nbackend = "{monitor_backend}"\n' if monitor_backend is not None else "")
            + f'[recording]\nfolder = "{f / "rec"}"\nflush_interval = 0.05\n'
            + (f"[foxglove]\nenabled = true\nport = {foxglove_port}\n" if foxglove_port is not None else "")
        )
        ecu = (
            can_section
            + f'[vehicle]\nroute = "{route}"\nexit_lane = {lane}\nstart_s = 10.0\nstart_v = 0.0\ncommand_timeout = '
            f"{COMMAND_TIMEOUT}\n"
        )
        for t, action in driver:
            ecu += f'[[vehicle.driver]]\nt = {t}\naction = "{action}"\n'
        for kind, message, start, end in faults:
            ecu += f'[[vehicle.faults]]\nkind = "{kind}"\nmessage = "{message}"\nstart = {start}\nend = {end}\n'
        (f / "ecu.toml").write_text(ecu)

    def start(self) -> None:
        py = sys.executable
        self._spawn(
            "buslog",
            [py, "-m", "can.logger", "-i", self.t.interface, "-c", self.t.channel, "-f", str(self.folder / "bus.log")],
        )
        self._spawn("ctrl", [py, "-m", "vehicle_ctrl.cli", "run", "--config", str(self.folder / "ctrl.toml")])
        self._spawn("twin", [py, "-m", "twin.service", "--config", str(self.folder / "twin.toml")])
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # the controller is up once its recording exists
            if list((self.folder / "rec").glob("*/events-0000.jsonl")):
                break
            for name, p in self.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited early: {(self.folder / f'{name}.stderr').read_text()[-2000:]}")
            time.sleep(0.1)
        # The simulated car is real-time too (a car's ECU does not get preempted by a test runner).
        rt = ["chrt", "-f", "40"] if os.geteuid() == 0 and shutil.which("chrt") else []
        self._spawn("ecu", [*rt, py, "-m", "vehicle_ctrl.cli", "ecu-sim", "--config", str(self.folder / "ecu.toml")])
        self.ecu_start = self._wait_for_ecu_clock()

    def _wait_for_ecu_clock(self, timeout: float = 60.0) -> float:
        """The monotonic time at which the ECU's clock (driver actions, faults) started.

        Process start-up takes seconds on a loaded machine, so the drive's schedule is
        timed from the ECU's own word, not from when it was spawned.
        """
        log = self.folder / "ecu.stderr"
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in log.read_text().split("\n")[:-1]:  # complete lines only: the ECU may be mid-write
                if line.startswith("{") and (msg := json.loads(line)).get("event") == "started":
                    return float(msg["start_monotonic"])
            if self.procs["ecu"].poll() is not None:
                raise RuntimeError(f"ecu exited early: {log.read_text()[-2000:]}")
            time.sleep(0.05)
        raise RuntimeError(f"the ECU did not start its clock within {timeout:.0f} s: {log.read_text()[-2000:]}")

    def sleep_until(self, ecu_time: float) -> None:
        """Sleep until the ECU's clock reads `ecu_time` seconds (the times of the driver actions and faults)."""
        time.sleep(max(0.0, self.ecu_start + ecu_time - time.monotonic()))

    def stop(self, kill_controller: bool = False, after_kill: float = 0.5) -> Drive:
        drive = Drive(self.folder, bus_log=self.folder / "bus.log")
        ctrl = self.procs["ctrl"]
        if kill_controller:
            ctrl.send_signal(signal.SIGKILL)
            time.sleep(after_kill)
        order = ["ctrl", "ecu", "twin", "buslog"] if not kill_controller else ["ecu", "twin", "buslog"]
        for name in order:
            p = self.procs[name]
            if p.poll() is None:
                p.send_signal(signal.SIGINT if name == "buslog" else signal.SIGTERM)
            try:
                out, _ = p.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                out, _ = p.communicate()
            if name == "ecu" and out.strip():
                drive.ecu_summary = json.loads(out.strip().splitlines()[-1])
        ctrl.wait(10)
        drive.ctrl_returncode = ctrl.returncode
        drive.ctrl_stderr = (self.folder / "ctrl.stderr").read_text()
        drive.twin_stderr = (self.folder / "twin.stderr").read_text()
        return drive

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(10)
