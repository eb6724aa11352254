"""`vehicle-ctrl`: one command, one subcommand per job.

Heavy imports (torch, libsumo) happen inside the subcommands, so `vehicle-ctrl
can ...` starts fast on a test bench.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .learn import cli as learn_cli


def _not_available(feature: str):
    def run(_args: argparse.Namespace) -> int:
        print(f"vehicle-ctrl: '{feature}' is not yet available in this version", file=sys.stderr)
        return 2

    return run


def _cmd_can_encode(args: argparse.Namespace) -> int:
    from .can.codec import CanCodec
    from .can.tools import encode_frame

    try:
        print(encode_frame(CanCodec(args.dbc), args.message, args.signals, args.counter))
    except (KeyError, ValueError) as exc:
        print(f"vehicle-ctrl can encode: {exc}", file=sys.stderr)
        return 2
    return 0


def _cmd_can_check(args: argparse.Namespace) -> int:
    from .can.codec import CanCodec
    from .can.tools import check_log, format_report

    if not Path(args.logfile).is_file():
        print(f"vehicle-ctrl can check: no such file: {args.logfile}", file=sys.stderr)
        return 2
    try:
        report = check_log(CanCodec(args.dbc), args.logfile)
    except (ValueError, OSError) as exc:
        print(f"vehicle-ctrl can check: cannot read {args.logfile}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0 if report["ok"] else 1


def _cmd_can_export(args: argparse.Namespace) -> int:
    from .runtime.recorder import export_can

    try:
        n = export_can(args.recording, args.out)
    except (FileNotFoundError, ValueError, StopIteration) as exc:
        print(f"vehicle-ctrl can export: {args.recording}: {exc or 'an empty recording'}", file=sys.stderr)
        return 2
    print(f"{args.out}: {n} frames on the drive's wall clock")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from . import logs
    from .runtime.service import prepare, run

    listener = logs.setup()
    try:
        return prepare(args.config) if args.prepare else run(args.config, args.foxglove)
    finally:
        listener.stop()


def _cmd_keys(args: argparse.Namespace) -> int:
    from .twin_link.curve import make_keys

    folder = make_keys(args.out)
    print(
        f"CURVE keys in {folder}: the twin needs twin.key_secret and clients/; the car controller.key_secret and "
        f"twin.key"
    )
    return 0


def _cmd_ecu_sim(args: argparse.Namespace) -> int:
    from .harness.ecu_service import run

    return run(args.config, args.fault, args.duration)


DEFAULT_POLICY = "models/gcbf_mbpo"
FOXGLOVE_PORT = 8765  # Foxglove's own default


def _policy(path: str | None):
    from .policy.format import load_policy
    from .resources import resolve

    return load_policy(resolve(path or DEFAULT_POLICY))


def _cmd_case_list(_args: argparse.Namespace) -> int:
    from .world.cases import case_names, load_case

    for name in case_names():
        c = load_case(name)
        print(
            f"{name:<12} {c.route:<9} exit {c.exit_lane}  {len(c.vehicles)} vehicles  "
            f"{Path(c.source).read_text().splitlines()[0].lstrip('# ')}"
        )
    return 0


def _cmd_case_run(args: argparse.Namespace) -> int:
    from .harness.case_run import run_case
    from .policy.format import PolicyError
    from .world.cases import CaseError, load_case

    try:
        case = load_case(args.case)
        policy = _policy(args.policy)
    except (CaseError, PolicyError) as exc:
        print(f"vehicle-ctrl case run: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else None
    if out:
        out.mkdir(parents=True, exist_ok=True)
    live = None
    if args.foxglove is not None:
        from .viewer.live import LiveView

        live = LiveView(args.foxglove)
        print(f"Foxglove live view on ws://127.0.0.1:{live.port} (the run is paced at real time)", file=sys.stderr)
    try:
        summary = run_case(case, policy, monitor=not args.no_monitor, out=out, live=live)
    finally:
        if live:
            live.close()
    if args.json:
        print(json.dumps(summary))
    else:
        print(" ".join(f"{k}={v}" for k, v in summary.items()))
    return 0


def _cmd_mcap(args: argparse.Namespace) -> int:
    from .viewer.mcap_export import convert, frame_count

    try:
        out = convert(args.recording, args.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"vehicle-ctrl mcap: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"mcap": str(out), "messages": frame_count(out)}, indent=2))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from .policy.format import PolicyError
    from .runtime.replay import RecordingError, format_report, replay

    try:
        report = replay(args.recording, args.policy)
    except (RecordingError, PolicyError) as exc:
        print(f"vehicle-ctrl replay: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report.to_dict(), indent=2) if args.json else format_report(report))
    return 0 if report.match else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from .harness.demo import run_demo

    return run_demo(_policy(args.policy), Path(args.out), monitor=not args.no_monitor)


def _add_can(sub: argparse._SubParsersAction) -> None:
    from .can.codec import DEFAULT_DBC

    p = sub.add_parser("can", help="CAN matrix tools")
    p.add_argument("--dbc", default=str(DEFAULT_DBC), help="DBC file (default: the project's dbc/vehicle.dbc)")
    can_sub = p.add_subparsers(dest="can_command", required=True)
    enc = can_sub.add_parser("encode", help="print one frame in candump form, counter and checksum filled")
    enc.add_argument("message")
    enc.add_argument("signals", nargs="*", metavar="SIGNAL=VALUE")
    enc.add_argument("--counter", type=int, default=0)
    enc.set_defaults(func=_cmd_can_encode)
    chk = can_sub.add_parser("check", help="check a CAN log (.log/.asc/.blf) against the matrix")
    chk.add_argument("logfile")
    chk.add_argument("--json", action="store_true")
    chk.set_defaults(func=_cmd_can_check)
    exp = can_sub.add_parser(
        "export", help="a recording's CAN frames as .asc, .blf, .log or .csv, stamped on the drive's wall clock"
    )
    exp.add_argument("recording", help="a recording folder (or a case run's --out)")
    exp.add_argument("out", help="the file to write; its suffix picks the format")
    exp.set_defaults(func=_cmd_can_export)


def _add_runtime(sub: argparse._SubParsersAction) -> None:
    """The programs on the car and the bench: the service, its keys, the simulated ECU."""
    run = sub.add_parser("run", help="the real-time controller service (what runs on the car PC)")
    run.add_argument("--config", help="TOML config (see systemd/vehicle-ctrl.toml); embedded defaults without it")
    run.add_argument(
        "--prepare",
        action="store_true",
        help="build what this config caches (the compiled monitor and policy step) and exit, without the bus: run "
        "once after an install",
    )
    run.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=FOXGLOVE_PORT,
        metavar="PORT",
        help=f"serve the drive live on a Foxglove WebSocket (the config's [foxglove] host, loopback by default; "
        f"port {FOXGLOVE_PORT})",
    )
    run.set_defaults(func=_cmd_run)
    keys = sub.add_parser("keys", help="make the CURVE key pairs of the twin link ([twin] curve_keys of both configs)")
    keys.add_argument("out", help="folder to write the keys into (created)")
    keys.set_defaults(func=_cmd_keys)
    ecu = sub.add_parser("ecu-sim", help="simulated vehicle ECU on a CAN bus (HIL)")
    ecu.add_argument("--config", help="TOML config (see systemd/ecu-sim.toml)")
    ecu.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:MESSAGE:START:END",
        help="inject a fault, e.g. drop:EGO_POSE:5:6, corrupt_checksum:EGO_MOTION:3:4, silence::8:9, "
        "freeze_counter:VEHICLE_STATUS:2:3, error_frames::1:2",
    )
    ecu.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until SIGTERM)")
    ecu.set_defaults(func=_cmd_ecu_sim)


def _add_drives(sub: argparse._SubParsersAction) -> None:
    """Closed-loop case runs, replay, MCAP export, the demo."""
    case = sub.add_parser("case", help="closed-loop runs of scripted cases (twin case format)")
    case_sub = case.add_subparsers(dest="case_command", required=True)
    case_sub.add_parser("list", help="the shipped cases").set_defaults(func=_cmd_case_list)
    crun = case_sub.add_parser("run", help="run one case through the real stack, faster than real time")
    crun.add_argument("case", metavar="NAME_OR_FILE")
    crun.add_argument("--policy", help=f"policy file (default: {DEFAULT_POLICY})")
    crun.add_argument("--no-monitor", action="store_true", help="run without the GCBF monitor (limiters stay)")
    crun.add_argument("--out", help="folder for summary.json, birdseye.png and the recording")
    crun.add_argument("--json", action="store_true", help="print the summary as JSON")
    crun.add_argument(
        "--foxglove",
        type=int,
        nargs="?",
        const=FOXGLOVE_PORT,
        metavar="PORT",
        help=f"serve the drive live on a Foxglove WebSocket on loopback (default port {FOXGLOVE_PORT}), paced at "
        f"real time",
    )
    crun.set_defaults(func=_cmd_case_run)
    rep = sub.add_parser("replay", help="replay a recorded drive through the controller and compare decisions")
    rep.add_argument("recording", help="a recording folder, or a case run's --out folder")
    rep.add_argument("--policy", help="another policy: what would it have done on the same inputs?")
    rep.add_argument("--json", action="store_true")
    rep.set_defaults(func=_cmd_replay)
    mc = sub.add_parser("mcap", help="convert a recording to MCAP for Foxglove (scene, CAN raw and decoded, decisions)")
    mc.add_argument("recording", help="a recording folder, or a case run's --out folder")
    mc.add_argument("--out", help="the MCAP file (default: drive.mcap beside the recording folder)")
    mc.set_defaults(func=_cmd_mcap)
    demo = sub.add_parser("demo", help="the nine typical cases with the default policy and the monitor")
    demo.add_argument("--policy", help=f"policy file (default: {DEFAULT_POLICY})")
    demo.add_argument(
        "--out", default="out/demo", help="folder for the figures, summaries and table (default out/demo)"
    )
    demo.add_argument(
        "--no-monitor",
        action="store_true",
        help="the same cases without the GCBF monitor (to see what the policy does alone)",
    )
    demo.set_defaults(func=_cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vehicle-ctrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_can(sub)
    _add_runtime(sub)
    _add_drives(sub)
    learn_cli.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
