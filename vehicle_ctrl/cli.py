"""`vehicle-ctrl`: one command, one subcommand per job.

Heavy imports (torch, libsumo) happen inside the subcommands, so `vehicle-ctrl
can ...` starts fast on a test bench.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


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


def _cmd_run(args: argparse.Namespace) -> int:
    from . import logs
    from .runtime.service import run

    listener = logs.setup()
    try:
        return run(args.config)
    finally:
        listener.stop()


def _cmd_ecu_sim(args: argparse.Namespace) -> int:
    from .sim.ecu_service import run

    return run(args.config, args.fault, args.duration)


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vehicle-ctrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_can(sub)
    run = sub.add_parser("run", help="the real-time controller service (what runs on the car PC)")
    run.add_argument("--config", help="TOML config (see systemd/vehicle-ctrl.toml); embedded defaults without it")
    run.set_defaults(func=_cmd_run)
    ecu = sub.add_parser("ecu-sim", help="simulated vehicle ECU on a CAN bus (HIL)")
    ecu.add_argument("--config", help="TOML config (see systemd/ecu-sim.toml)")
    ecu.add_argument("--fault", action="append", default=[], metavar="KIND:MESSAGE:START:END",
                     help="inject a fault, e.g. drop:EGO_POSE:5:6, corrupt_checksum:EGO_MOTION:3:4, silence::8:9, freeze_counter:VEHICLE_STATUS:2:3, error_frames::1:2")
    ecu.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until SIGTERM)")
    ecu.set_defaults(func=_cmd_ecu_sim)
    for name in ("case", "replay", "demo", "train", "evaluate", "export"):
        sub.add_parser(name, help="not yet available").set_defaults(func=_not_available(name))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
