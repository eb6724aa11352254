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


def _cmd_train(args: argparse.Namespace) -> int:
    from .learn.train import train
    from .learn.train_args import TrainArgs
    from .policy.format import PolicyError

    try:
        cfg = TrainArgs.from_namespace(args).config()
    except ValueError as exc:
        print(f"vehicle-ctrl train: {exc}", file=sys.stderr)
        return 2
    try:
        last = train(cfg, Path(args.out), resume=args.resume)
    except PolicyError as exc:
        print(f"vehicle-ctrl train: --init-policy: {exc}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                k: last.get(k)
                for k in (
                    "env_steps",
                    "ep_return",
                    "ep_violation",
                    "ep_cost",
                    "collision_rate",
                    "success_rate",
                    "wall_s",
                )
            }
        )
    )
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .learn.env import EnvConfig
    from .learn.evaluate import evaluate, evaluate_suite

    if args.suite:
        if args.conflicts or args.slow_leaders or args.shield:
            print(
                "vehicle-ctrl evaluate: a --suite fixes its own episodes; use --monitor, not --conflicts, "
                "--slow-leaders "
                "or --shield",
                file=sys.stderr,
            )
            return 2
        result = evaluate_suite(args.policy, args.suite, monitor=args.monitor)
    else:
        if args.monitor:
            print("vehicle-ctrl evaluate: --monitor goes with --suite (random episodes take --shield)", file=sys.stderr)
            return 2
        try:
            config = EnvConfig(conflicts=args.conflicts, slow_leaders=args.slow_leaders, shield=args.shield)
        except ValueError as exc:
            print(f"vehicle-ctrl evaluate: {exc}", file=sys.stderr)
            return 2
        result = evaluate(args.policy, args.episodes, args.seed, config)
    text = json.dumps(result, indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)
    return 0


def _cmd_select(args: argparse.Namespace) -> int:
    from .learn.select import select_snapshot

    try:
        result = select_snapshot(Path(args.run), jobs=args.jobs, every=args.every)
    except (FileNotFoundError, ValueError) as exc:
        print(f"vehicle-ctrl select: {exc}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {k: result[k] for k in ("chosen", "rule", "suite", "suite_version")}
            | {"chosen_figures": result["table"][0]},
            indent=2,
        )
    )
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .learn.evaluate import evaluate
    from .learn.export import export, suite_summaries

    ckpt = Path(args.checkpoint)
    ckpt = ckpt / "checkpoint.pt" if ckpt.is_dir() else ckpt
    evaluation = evaluate(ckpt, args.evaluate) if args.evaluate else None
    suites = (
        suite_summaries([json.loads(Path(f).read_text()) for f in args.suite_results]) if args.suite_results else None
    )
    print(export(ckpt, args.out, evaluation, suites))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .learn.compare import write_report
    from .learn.study import run_study

    study, report = Path(args.runs), Path(args.report)
    try:
        if not args.report_only:
            run_study(
                args.algos,
                args.seeds,
                args.steps,
                study,
                Path(args.out),
                ray_address=args.ray or None,
                use_ray=args.ray is not None,
                test_episodes=args.test_episodes,
            )
        write_report(study, report)
    except (ValueError, RuntimeError) as exc:
        print(f"vehicle-ctrl compare: {exc}", file=sys.stderr)
        return 2
    print(f"report: {report}")
    return 0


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


def _add_train(sub: argparse._SubParsersAction) -> None:
    """Training: the options are learn/train_args.py's TrainArgs fields."""
    from .learn.train_args import add_arguments

    tr = sub.add_parser("train", help="train a policy (GCBF-MBPO, adaptive-alpha GCBF-MBPO, MBPO, CPO)")
    add_arguments(tr)
    tr.set_defaults(func=_cmd_train)


def _add_learning_tools(sub: argparse._SubParsersAction) -> None:
    """Evaluating, selecting, exporting and comparing policies."""
    ev = sub.add_parser("evaluate", help="evaluate an exported policy or a checkpoint on the environment (JSON)")
    ev.add_argument("policy", metavar="POLICY_OR_CHECKPOINT")
    ev.add_argument("--episodes", type=int, default=18)
    ev.add_argument("--seed", type=int, default=1000)
    ev.add_argument(
        "--conflicts",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="evaluate with that share of episodes holding a vehicle that cuts across (see train --conflicts)",
    )
    ev.add_argument(
        "--slow-leaders",
        type=float,
        default=0.0,
        metavar="SHARE",
        help="evaluate with that share of episodes holding a slow vehicle ahead (see train --slow-leaders)",
    )
    ev.add_argument(
        "--shield",
        action="store_true",
        help="drive behind the runtime GCBF monitor and limiter chain (see train --shield)",
    )
    ev.add_argument(
        "--suite",
        choices=("validation", "test"),
        help="drive the fixed suite instead (random traffic, conflicts, slow leaders, stopped queues): "
        "validation to choose, test to measure",
    )
    ev.add_argument("--monitor", action="store_true", help="with --suite: behind the runtime monitor and limiter chain")
    ev.add_argument("--out", metavar="FILE", help="also write the JSON there")
    ev.set_defaults(func=_cmd_evaluate)
    se = sub.add_parser("select", help="choose a run's snapshot on the validation suite (writes RUN/selection.json)")
    se.add_argument("run", help="a run folder with snapshots/ (train --snapshot-every)")
    se.add_argument("--jobs", type=int, default=2, help="evaluation processes (default 2)")
    se.add_argument(
        "--every",
        type=int,
        default=1,
        metavar="K",
        help="evaluate every K-th snapshot, and always the last (default 1)",
    )
    se.set_defaults(func=_cmd_select)
    ex = sub.add_parser("export", help="export a checkpoint as TorchScript + metadata for the controller")
    ex.add_argument("checkpoint")
    ex.add_argument("--out", required=True, help="models/NAME (writes NAME.pt and NAME.json)")
    ex.add_argument("--evaluate", type=int, default=0, metavar="EPISODES", help="also evaluate and store the metrics")
    ex.add_argument(
        "--suite-results",
        nargs="+",
        metavar="FILE",
        help="JSON files from evaluate --suite ... --out FILE, stored in the metadata (their failure lists left out)",
    )
    ex.set_defaults(func=_cmd_export)
    cmp_ = sub.add_parser(
        "compare", help="the paper's comparison: algorithms x seeds, each run's results in a study folder, one report"
    )
    cmp_.add_argument("--algos", nargs="+", default=["ada-gcbf", "gcbf", "mbpo", "cpo"], metavar="ALGO")
    cmp_.add_argument("--steps", type=int, default=2_000_000, help="interactions per run (default: the paper's)")
    cmp_.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    cmp_.add_argument("--runs", default="docs/study", help="the study folder: each run's small results (committed)")
    cmp_.add_argument("--out", default="runs/study", help="the run folders, with checkpoints (not committed)")
    cmp_.add_argument("--report", default="docs/results.md")
    cmp_.add_argument("--report-only", action="store_true", help="write the report from the study folder alone")
    cmp_.add_argument(
        "--ray",
        nargs="?",
        const="",
        metavar="ADDRESS",
        help="run each (algorithm, seed) as a Ray task; no address: a local Ray instance",
    )
    cmp_.add_argument(
        "--test-episodes",
        type=int,
        metavar="N",
        help="evaluate on the first N test-suite episodes only (smoke runs; default: all)",
    )
    cmp_.set_defaults(func=_cmd_compare)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vehicle-ctrl", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_can(sub)
    _add_runtime(sub)
    _add_drives(sub)
    _add_train(sub)
    _add_learning_tools(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
