"""Number formatting shared by the report's sections."""

from __future__ import annotations


def ms(x: float) -> str:
    return f"{x:.2f} ms"


def spread(s: dict, fmt: str = "{:.2f}") -> str:
    return f"{fmt.format(s['median'])} ({fmt.format(s['min'])}-{fmt.format(s['max'])}, {s['runs']} runs)"


def met(ok: bool) -> str:
    return "met" if ok else "**not met**"


def provenance(d: dict) -> str:
    m = d.get("machine", {})
    return (
        f"_Measured {d.get('date', '?')} on {m.get('platform', '?')}, {m.get('cpus', '?')} CPUs, Python "
        f"{m.get('python', '?')}._\n"
    )


def backend_text(backend: str) -> str:
    return (
        'compiled (`backend = "compile"`, as in the car config)'
        if backend == "compile"
        else "traced (the embedded default)"
    )
