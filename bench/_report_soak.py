"""docs/performance.md's soak sections: the three-process soak, its baselines, and the soak against cyclictest."""

from __future__ import annotations

from ._format import backend_text, met, ms, provenance


def _soak_table(d: dict) -> list[str]:
    """The soak's title, command and table of figures."""
    p, s = d["period_ms"], d["machine_sleep_10ms_latency_ms"]
    slot = d.get("send_offset_s")
    slot_text = f"{slot * 1000:g} ms" if slot is not None else "the default 10 ms"
    lines = [
        f"## Soak: {d['minutes']:g} min, three processes on a real bus",
        "",
        f"vehicle-twin (random traffic), ecu-sim and vehicle-ctrl as separate processes, {d['transport']}; "
        f"the CONTROL_CMD periods come from a `can.logger` process on the bus. Frames leave at the send slot, "
        f"{slot_text} after each tick; the monitor runs {backend_text(d.get('monitor_backend', 'trace'))}, "
        f"the policy step {'compiled' if d.get('policy_backend') == 'compile' else 'as TorchScript'}. "
        f"`.venv/bin/python -m bench.soak --minutes {d['minutes']:g}"
        f"{' --monitor-backend compile' if d.get('monitor_backend') == 'compile' else ''}"
        f"{' --policy-backend compile' if d.get('policy_backend') == 'compile' else ''}`",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| CONTROL_CMD frames | {d['command_frames']} | |",
        f"| period p50 / mean | {ms(p['p50'])} / {ms(p['mean'])} | 20 ms |",
        f"| p99 \\|period - 20 ms\\| | {ms(p['p99_abs_dev'])} | <= 1 ms: {met(p['p99_abs_dev'] <= 1.0)} |",
        f"| max period | {ms(p['max'])} | |",
        f"| gaps over 2 periods | {d['gaps_over_2_periods']} ({d['gap_share']:.2%}) | none: "
        f"{met(d['gaps_over_2_periods'] == 0)} |",
        *(
            [
                f"| of which while the machine stalled (the real-time probe, too, slept over 20 ms) | "
                f"{d['gaps_during_machine_stalls']} | |"
            ]
            if "gaps_during_machine_stalls" in d
            else []
        ),
        *(
            [
                f"| of which while or within 100 ms after the machine stalled | "
                f"{d['gaps_during_or_just_after_machine_stalls']} | |"
            ]
            if "gaps_during_or_just_after_machine_stalls" in d
            else []
        ),
        f"| decision deadline misses | {d['deadline_misses']} of {d['decisions']} decisions | counted |",
        f"| send-slot misses (tick computed after its slot) | {d.get('send_slot_misses', 'n/a')} | counted |",
        f"| tick lag p50 / p99 | {ms(d['tick_lag_ms']['p50'])} / {ms(d['tick_lag_ms']['p99'])} | |",
        f"| decision compute p50 / p99 (in the loop, beside the twin and the ECU on 2 cores) | "
        f"{ms(d['decision_compute_ms']['p50'])} / {ms(d['decision_compute_ms']['p99'])} | |",
        f"| age of newest ego state at decision p50 / p99 (loop clock) | {ms(d['ego_age_ms']['p50'])} / "
        f"{ms(d['ego_age_ms']['p99'])} | |",
        (
            f"| age of newest ego frame at decision, from its kernel receive stamp, p50 / p99 | "
            f"{ms(d['ego_frame_age_ms']['p50'])} / "
            f"{ms(d['ego_frame_age_ms']['p99'])} | |"
            if d.get("ego_frame_age_ms")
            else "| age of newest ego frame from its receive stamp | not measured | |"
        ),
        f"| age of newest twin message at decision p50 / p99 | {ms(d['traffic_age_ms']['p50'])} / "
        f"{ms(d['traffic_age_ms']['p99'])} | |",
        f"| controller RSS start / end / growth | {d['controller_rss_kib']['start']} / "
        f"{d['controller_rss_kib']['end']} / "
        f"{d['controller_rss_kib']['growth']} KiB | |",
        f"| controller RSS growth over the second half | "
        f"{d['controller_rss_kib'].get('growth_second_half', 'n/a')} KiB | flat |",
        *(
            [
                f"| cyclictest ({d['cyclictest_ms']['priority']}, {d['cyclictest_ms']['interval_ms']} ms, in the "
                f"same run) p50 / p99 / max "
                f"| {ms(d['cyclictest_ms']['p50'])} / {ms(d['cyclictest_ms']['p99'])} / "
                f"{ms(d['cyclictest_ms']['max'])} | |",
                f"| p99 \\|period - 20 ms\\| / cyclictest p99 | {d['period_p99_error_to_cyclictest_p99']:.2f} "
                f"| <= 1.5: {met(d['period_p99_error_to_cyclictest_p99'] <= 1.5)} |",
            ]
            if d.get("period_p99_error_to_cyclictest_p99") is not None
            else []
        ),
        f"| baseline: 10 ms sleep ({s.get('priority', 'normal priority, first minute')}), p50 / p99 / max wake-up"
        f"{', sleeps over 20 ms' if 'stalls_over_20ms' in s else ''} | {ms(s['p50'])} / {ms(s['p99'])} / "
        f"{ms(s['max'])}"
        f"{' / ' + str(s['stalls_over_20ms']) if 'stalls_over_20ms' in s else ''} | |",
    ]
    return lines


def _soak_baseline(d: dict) -> list[str]:
    """The send-at-once baseline of the same session, if measured."""
    p = d["period_ms"]
    lines: list[str] = []
    base = d.get("baseline")
    if base:
        bp = base["period_ms"]
        lines += [
            "",
            f"Baseline in the same session, frames sent as soon as each tick is computed (`--send-offset 0`, "
            f"{base['minutes']:g} min): p99 |period - 20 ms| {ms(bp['p99_abs_dev'])} (send slot: "
            f"{ms(p['p99_abs_dev'])}, "
            f"x{bp['p99_abs_dev'] / max(p['p99_abs_dev'], 1e-9):.1f}), max {ms(bp['max'])}, "
            f"{base['gaps_over_2_periods']} gaps over 2 periods.",
        ]
    return lines


def _soak_pinned(d: dict) -> list[str]:
    """The pinned soak (where the gaps come from), if measured."""
    lines: list[str] = []
    pinned = d.get("pinned")
    if pinned:
        pp, ps = pinned["period_ms"], pinned["machine_sleep_10ms_latency_ms"]
        lines += [
            "",
            f"Where the gaps come from: the same soak with the controller and the probe pinned to CPU "
            f"{pinned['loop_cpu']} "
            f"and the twin, the ECU and the logger to the other (`--loop-cpu {pinned['loop_cpu']}`, "
            f"{pinned['minutes']:g} min, "
            f"{pinned['date']}): {pinned['gaps_over_2_periods']} gaps over 2 periods, "
            f"{pinned['gaps_during_machine_stalls']} of them while the probe on the loop's own CPU slept over 20 ms "
            f"(its longest sleep {ms(ps['max'])}, {ps['stalls_over_20ms']} over 20 ms); p99 |period - 20 ms| "
            f"{ms(pp['p99_abs_dev'])}, max {ms(pp['max'])}, {pinned['send_slot_misses']} send-slot misses, "
            f"decision compute p99 "
            f"{ms(pinned['decision_compute_ms']['p99'])}. Unpinned, the probe sees only the CPU it happens to run on, "
            "so a gap it does not explain may be the other CPU's stall. Pinned, the whole controller (the loop, the "
            "recorder and the ZeroMQ threads) shares one of this VM's two vCPUs, which costs it jitter; on the car "
            "PC the loop gets an isolated core of its own (`[loop] cpu_affinity`, systemd/vehicle-ctrl.toml).",
        ]
    return lines


def soak(d: dict) -> list[str]:
    lines = _soak_table(d) + _soak_baseline(d) + _soak_pinned(d)
    lines += [
        "",
        "The frame schedule is absolute (no drift), so the mean period is 20 ms whatever the stalls. python-can's "
        "udp_multicast stamps each frame with the kernel's receive time (SO_TIMESTAMPNS), so the periods are the "
        "sender's, not the logger's scheduling. Without the send slot, every fifth tick (the one with the decision) "
        "left late by its compute time and the next one early; with it, what is left is the VM stalling the "
        "SCHED_FIFO loop (see the sleep baseline: this VM has no real-time kernel). The ego-state age on the loop "
        "clock "
        "counts from the tick that drained the frame (the parser takes the loop's time, for deterministic replay), "
        "so it "
        "cannot see the wait in the socket; the ego frame's age from its kernel receive stamp (python-can's timestamp, "
        "wall clock) does. The twin-message age is measured from its receipt.",
        "",
        provenance(d),
    ]
    return lines


def soak_cyclictest(d: dict) -> list[str]:
    c, p = d["cyclictest_ms"], d["period_ms"]
    ratio = d["period_p99_error_to_cyclictest_p99"]
    return [
        f"## Soak against cyclictest: {d['minutes']:g} min",
        "",
        "The short soak with `cyclictest` (rt-tests) running beside it at the loop's priority and period, so the "
        "command period's jitter is read against what this machine gives any real-time thread in the same minutes. "
        f"Monitor {backend_text(d.get('monitor_backend', 'trace'))}, policy step as TorchScript. "
        f"`.venv/bin/python -m bench.soak --minutes {d['minutes']:g}`",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| p99 \\|period - 20 ms\\| (bus) | {ms(p['p99_abs_dev'])} | |",
        f"| cyclictest p50 / p99 / max ({c['priority']}, {c['interval_ms']} ms) | {ms(c['p50'])} / "
        f"{ms(c['p99'])} / {ms(c['max'])} | |",
        f"| ratio | {ratio:.2f} | <= 1.5: {met(ratio <= 1.5)} |",
        "",
        "The loop's p99 error stays near 0.11 ms from run to run, while cyclictest's p99 moves between 0.035 and "
        "0.30 ms "
        "with the machine's load, so the ratio swings (0.35 to 3.1 in 1-2 minute soaks). What is left of the error is "
        "on the send path (python-can's udp_multicast through the test's network namespace), which cyclictest does not "
        "see. Without packing the frames ahead of their slot and the 0.3 ms spin at the end of each wait "
        "(`runtime/realtime.sleep_until`), the same soak measured 0.365 ms.",
        "",
        provenance(d),
    ]
