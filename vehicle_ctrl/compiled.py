"""Fixed-shape graphs compiled ahead of time (AOTInductor), cached on disk per code and configuration.

Used for the two graphs on the controller's hot path: the GCBF monitor's
evaluation and the policy step (observation and policy network).

Why ahead of time: each is a few hundred tiny tensor ops. A traced graph
pays the interpreter's per-op cost, and `torch.compile` pays Python guard
and buffer-allocation overhead on every call (together more than the fused
kernel itself). AOTInductor exports the graph once, compiles it to a
shared library with a C++ wrapper, and calls it with no Python in between
(bench/monitor.py and bench/decision.py measure the backends).

A package is keyed by everything that changes the compiled code: the
sources of the module that builds the graph and of every vehicle_ctrl
module it imports, read from the imports themselves (`source_closure`),
its numbers (configuration, or a policy file's digest), the input shapes,
the torch version and the CPU.
Building the monitor takes 30-50 s on the 2-core VM, the policy step about
15 s, once per update (`vehicle-ctrl run --prepare` at install time); a
service start that must build tells systemd to wait for it (`on_build`).
Every loaded package is checked against the uncompiled module on a
reference input before it is used; a package that fails to load or to
agree is rebuilt.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import logging
import os
import platform
from collections.abc import Callable, Sequence
from functools import cache
from pathlib import Path
from types import MappingProxyType
from typing import TypeVar

import torch

from .cache import cache_dir

log = logging.getLogger(__name__)
T = TypeVar("T")


# A single-threaded kernel whatever the builder's thread count: inductor otherwise emits an
# OpenMP parallel region sized by the building process (an install shell has all cores), and
# the control loop would wake a non-real-time thread pool on every decision for a tiny graph.
BUILD_OPTIONS = MappingProxyType({"cpp.threads": 1})
# Agreement with the uncompiled module per dtype: float64 to rounding (the monitor), float32
# to a few units of its last place (a network's matrix products may sum in another order).
_TOLERANCE = {torch.float64: 1e-9, torch.float32: 1e-5}


class CompiledGraphError(RuntimeError):
    """The package could not be built, loaded, or does not agree with the uncompiled module."""


def graph_runner(
    name: str,
    module: torch.nn.Module,
    example: tuple[torch.Tensor, ...],
    builder: str,
    numbers: dict,
    on_build: Callable[[], None] | None = None,
) -> Callable[..., list[torch.Tensor]]:
    """What every user of a compiled graph gives: its name (the cache folder), the module and an example input, the
    module that builds it (`__name__`: its imports key the package) and the numbers the graph bakes in."""
    return load_or_build(name, module, example, package_key(builder, numbers, example), on_build)


def compiled_or(
    what: str, build: Callable[[], T], fallback_name: str, fallback: Callable[[], T], logger: logging.Logger
) -> tuple[T, str]:
    """`build()`, the compiled thing, and "compile"; where that fails (no C++ compiler, a graph the exporter or
    converter refuses, a package that disagrees), one warning line and `fallback()` with its name."""
    try:
        return build(), "compile"
    except Exception as exc:
        warn_fallback(logger, what, fallback_name, exc)
        return fallback(), fallback_name


def warn_fallback(logger: logging.Logger, what: str, fallback: str, exc: Exception) -> None:
    """One warning line for a compiled graph that could not be used (a compiler's error runs to pages)."""
    first_line = (str(exc).strip().splitlines() or [""])[0]
    logger.warning("%s 'compile' failed (%s: %s); using '%s'", what, type(exc).__name__, first_line, fallback)


@cache
def source_closure(root: str) -> tuple[str, ...]:
    """`root` and every vehicle_ctrl module it imports, directly or through others, sorted.

    More than a graph contains (a module imported for its types counts too): a change there rebuilds a package it
    did not need to, where a list kept by hand, once a module is left off, keeps a stale one.
    """
    seen: set[str] = set()
    todo = [root]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        spec = importlib.util.find_spec(name)
        package = name if spec.submodule_search_locations else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(Path(spec.origin).read_text())):
            if isinstance(node, ast.ImportFrom):
                base = importlib.util.resolve_name("." * node.level + (node.module or ""), package)
                candidates = [base] + [f"{base}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            else:
                continue
            todo += [c for c in candidates if c.split(".")[0] == "vehicle_ctrl" and _is_module(c)]
    return tuple(sorted(seen))


def _is_module(name: str) -> bool:
    """Whether `name` is a module (not a function or class imported from one)."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ModuleNotFoundError, AttributeError, ValueError):
        return False


def package_key(root: str, numbers: dict, example: Sequence[torch.Tensor]) -> str:
    """Digest of what the compiled code depends on: source files, configuration, shapes, torch version, CPU.

    `root`: the module that builds the graph (its `__name__`); its import closure is hashed.
    """
    h = hashlib.sha256()
    for name in source_closure(root):
        h.update(name.encode())
        h.update(Path(importlib.util.find_spec(name).origin).read_bytes())
    h.update(repr(sorted(numbers.items())).encode())
    h.update(repr([(tuple(t.shape), str(t.dtype)) for t in example]).encode())
    # The package is machine code for the building CPU (-march=native): a cache copied to
    # another machine must not match.
    h.update(repr((torch.__version__, _cpu_signature(), dict(BUILD_OPTIONS))).encode())
    return h.hexdigest()[:16]


def _cpu_signature() -> str:
    """The CPU's architecture and instruction-set flags (what -march=native compiles for)."""
    try:
        flags = next((line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")), "")
    except OSError:
        flags = ""
    return f"{platform.machine()} {torch.backends.cpu.get_cpu_capability()} {flags}"


def load_or_build(
    name: str,
    module: torch.nn.Module,
    example: tuple[torch.Tensor, ...],
    key: str,
    on_build: Callable[[], None] | None = None,
) -> Callable[..., list[torch.Tensor]]:
    """The AOTInductor runner for `module` at the example's shapes, from the cache or freshly built.

    `name` ("monitor", "policy_step") names the package and its cache folder.
    The runner accepts only the example's shapes and dtypes: its callers
    always pass the same fixed-size inputs.
    """
    path = cache_dir() / name / f"{name}-{key}.pt2"
    if path.exists():
        try:
            return _load_checked(module, example, path)
        except CompiledGraphError as exc:  # damaged or stale: rebuild it rather than run without it
            log.warning("%s; rebuilding it", exc)
            path.unlink(missing_ok=True)
    if on_build is not None:
        on_build()
    log.info("building the compiled graph %s (once per code and configuration)", path.name)
    _build(module, example, path)
    return _load_checked(module, example, path)


def _load_checked(
    module: torch.nn.Module, example: tuple[torch.Tensor, ...], path: Path
) -> Callable[..., list[torch.Tensor]]:
    try:
        loader = torch._inductor.aoti_load_package(str(path), run_single_threaded=True).loader
    except Exception as exc:  # a truncated or foreign file: say which
        raise CompiledGraphError(f"cannot load compiled package {path}: {type(exc).__name__}: {exc}") from exc

    def run(*inputs: torch.Tensor) -> list[torch.Tensor]:
        # The loader's flat call: the package's own __call__ re-parses its
        # input/output tree specs on every call (0.1 ms, a third of the run).
        return loader.boxed_run(list(inputs))

    _check_agrees(module, run, example, path)
    return run


def _build(module: torch.nn.Module, example: tuple[torch.Tensor, ...], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp{os.getpid()}.pt2")
    try:
        exported = torch.export.export(module, example, strict=False)
        # A copy: aoti_compile_and_package adds its own entries to the dict it is given.
        torch._inductor.aoti_compile_and_package(exported, package_path=str(tmp), inductor_configs=dict(BUILD_OPTIONS))
        os.replace(tmp, path)  # atomic: a build killed half-way never leaves a package behind
    except Exception as exc:
        raise CompiledGraphError(f"cannot build compiled package {path}: {type(exc).__name__}: {exc}") from exc
    finally:
        tmp.unlink(missing_ok=True)


def _check_agrees(module: torch.nn.Module, runner, example: tuple[torch.Tensor, ...], path: Path) -> None:
    with torch.inference_mode():
        want = module(*example)
        got = runner(*example)
    want = (want,) if isinstance(want, torch.Tensor) else tuple(want)  # the runner always returns a list
    agree = len(want) == len(got) and all(
        w.shape == g.shape
        and w.dtype == g.dtype
        and (
            torch.allclose(w, g, rtol=_TOLERANCE[w.dtype], atol=_TOLERANCE[w.dtype])
            if w.is_floating_point()
            else torch.equal(w, g)
        )
        for w, g in zip(want, got)
    )
    if not agree:
        raise CompiledGraphError(f"compiled package {path} disagrees with the uncompiled module")
