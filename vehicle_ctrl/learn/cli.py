"""The learning subcommands of `vehicle-ctrl`: train, distill, evaluate, select, export, compare.

Their heavy imports (torch, libsumo) happen inside each command, so building the parser stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction) -> None:
    _add_train(sub)
    _add_distill(sub)
    _add_learning_tools(sub)


def _cmd_train(args: argparse.Namespace) -> int:
    from ..policy.format import PolicyError
    from .train import SUMMARY_KEYS, train
    from .train_args import TrainArgs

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
    print(json.dumps({k: last.get(k) for k in SUMMARY_KEYS}))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from ..safety.monitor_stop import CONTROLLER_RELEASE_AFTER
    from .env import EnvConfig
    from .evaluate import evaluate, evaluate_suite

    if args.suite:
        if args.conflicts or args.slow_leaders or args.shield:
            print(
                "vehicle-ctrl evaluate: a --suite fixes its own episodes; use --monitor, not --conflicts, "
                "--slow-leaders "
                "or --shield",
                file=sys.stderr,
            )
            return 2
        if args.release_after is not None and not args.monitor:
            print("vehicle-ctrl evaluate: --release-after goes with --monitor", file=sys.stderr)
            return 2
        release_after = CONTROLLER_RELEASE_AFTER if args.release_after is None else args.release_after
        try:
            result = evaluate_suite(args.policy, args.suite, monitor=args.monitor, release_after=release_after)
        except ValueError as exc:  # EnvConfig's check of release_after
            print(f"vehicle-ctrl evaluate: {exc}", file=sys.stderr)
            return 2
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
    from .select import select_snapshot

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


def _read_results(paths: list[str] | None, flag: str) -> tuple[dict, dict] | None:
    if paths is None:
        return None
    try:
        alone, monitor = (json.loads(Path(p).read_text()) for p in paths)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{flag}: {exc}") from exc
    return alone, monitor


def _cmd_ship_check(args: argparse.Namespace) -> int:
    from .shipping import judge, measured

    try:
        candidate = measured(args.candidate, _read_results(args.candidate_results, "--candidate-results"), True)
        default = measured(args.default, _read_results(args.default_results, "--default-results"), True)
        verdict = judge(candidate, default)
    except (OSError, ValueError, KeyError) as exc:
        print(f"vehicle-ctrl ship-check: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(verdict, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0 if verdict["ships_on_validation"] else 1


def _cmd_export(args: argparse.Namespace) -> int:
    from .evaluate import evaluate
    from .export import export, suite_summaries

    ckpt = Path(args.checkpoint)
    ckpt = ckpt / "checkpoint.pt" if ckpt.is_dir() else ckpt
    evaluation = evaluate(ckpt, args.evaluate) if args.evaluate else None
    suites = (
        suite_summaries([json.loads(Path(f).read_text()) for f in args.suite_results]) if args.suite_results else None
    )
    print(export(ckpt, args.out, evaluation, suites, args.made_from))
    return 0


# `distill`'s options that are DistillConfig fields; left out, the field's default holds.
DISTILL_OPTIONS = (
    "rounds",
    "steps_per_round",
    "epochs",
    "intervention_weight",
    "guarded_share",
    "guarded_release_after",
    "seed",
    "label_backup_decel",
    "label_d_safe",
    "junction_labels",
    "lr_decay",
)


def _cmd_distill(args: argparse.Namespace) -> int:
    from ..policy.format import PolicyError
    from .distill import DistillConfig, distill, env_config_of, teacher_training_config

    try:
        env = env_config_of(teacher_training_config(args.teacher))
        if args.empty_share is not None:
            env = dataclasses.replace(env, empty_share=args.empty_share)
        given = {k: getattr(args, k) for k in DISTILL_OPTIONS if getattr(args, k) is not None}
        cfg = DistillConfig(teacher=args.teacher, env=env, **given)
    except (PolicyError, ValueError) as exc:
        print(f"vehicle-ctrl distill: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(distill(cfg, Path(args.out))[-1]))
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .compare import write_report
    from .study import run_study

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


def _add_train(sub: argparse._SubParsersAction) -> None:
    """Training: the options are learn/train_args.py's TrainArgs fields."""
    from .train_args import add_arguments

    tr = sub.add_parser("train", help="train a policy (GCBF-MBPO, adaptive-alpha GCBF-MBPO, MBPO, CPO)")
    add_arguments(tr)
    tr.set_defaults(func=_cmd_train)


def _add_distill(sub: argparse._SubParsersAction) -> None:
    """`distill`: DistillConfig's fields; an option left out keeps the field's default."""
    di = sub.add_parser(
        "distill", help="distil a policy behind the runtime monitor into one that drives alone (DAgger)"
    )
    di.add_argument("teacher", help="an exported policy (models/NAME): the teacher and the student's start")
    di.add_argument("--out", required=True, help="run folder: config.json, rounds.jsonl, snapshots/")
    di.add_argument("--rounds", type=int, help="DAgger rounds (default 4)")
    di.add_argument("--steps-per-round", type=int, help="the student's interactions per round (default 15,000)")
    di.add_argument("--epochs", type=int, help="passes over all the data after each round (default 60)")
    di.add_argument("--intervention-weight", type=float, help="weight of a label the monitor changed (default 1)")
    di.add_argument(
        "--guarded-share",
        type=float,
        metavar="P",
        help="share of the student's episodes driven behind the monitor, its stop ending one (default 0.5; 0: alone)",
    )
    di.add_argument(
        "--guarded-release-after",
        type=int,
        metavar="N",
        help="the guarded episodes behind the training shield as evaluate --monitor drives them: the limiter chain, "
        "a stop driven and released after N passing decisions (default 0: the stop ends the episode)",
    )
    di.add_argument("--seed", type=int, help="default 0")
    di.add_argument(
        "--label-backup-decel",
        type=float,
        metavar="A",
        help="m/s^2: the braking the labelling monitor's backup stop assumes (default: the runtime monitor's, 4)",
    )
    di.add_argument(
        "--label-d-safe",
        type=float,
        metavar="D",
        help="m: the labelling monitor's centre distance (default: the runtime monitor's, 3.5)",
    )
    di.add_argument(
        "--junction-labels",
        choices=("monitor", "teacher", "teacher-but-leaders"),
        help="inside the junction the label is the monitor's verdict on the teacher's action (default) or the "
        "teacher's own action: the monitor's braking taught on the approach only; teacher-but-leaders: the "
        "teacher's own action but where the monitor changes it for a car ahead on the ego's way",
    )
    di.add_argument(
        "--lr-decay",
        action="store_true",
        default=None,
        help="each round's fit lowers its learning rate to 0 over its epochs (cosine); default: constant",
    )
    di.add_argument(
        "--empty-share",
        type=float,
        metavar="P",
        help="share of the student's traffic loads with no random traffic (default: the teacher's training env's)",
    )
    di.set_defaults(func=_cmd_distill)


def _add_export(sub: argparse._SubParsersAction) -> None:
    """`export`: a checkpoint as the controller's TorchScript policy and its metadata."""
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
    ex.add_argument(
        "--made-from",
        metavar="TEXT",
        help="the runs before this checkpoint's (resumed with other settings, fine-tuned from), for the metadata",
    )
    ex.set_defaults(func=_cmd_export)


def _add_ship_check(sub: argparse._SubParsersAction) -> None:
    sc = sub.add_parser(
        "ship-check",
        help="may a policy replace the default? the shipping criterion on the validation suite (JSON; exit 0: yes)",
    )
    sc.add_argument("candidate", metavar="POLICY_OR_CHECKPOINT")
    sc.add_argument("--default", default="models/gcbf_mbpo", help="the policy it would replace (default: the default)")
    for who in ("candidate", "default"):
        sc.add_argument(
            f"--{who}-results",
            nargs=2,
            metavar=("ALONE", "MONITOR"),
            help=f"the {who}'s evaluate --suite validation results, alone and --monitor, instead of evaluating now",
        )
    sc.add_argument("--out", metavar="FILE", help="also write the JSON there")
    sc.set_defaults(func=_cmd_ship_check)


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
    ev.add_argument(
        "--release-after",
        type=int,
        metavar="N",
        help="with --monitor: a monitor stop ends at standstill after N passing decisions in a row, as the "
        "controller's [monitor] release_after (default: the controller's default); 0: the stop ends the episode",
    )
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
    _add_ship_check(sub)
    _add_export(sub)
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
