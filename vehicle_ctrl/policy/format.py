"""Policy files: a TorchScript module NAME.pt with its metadata NAME.json beside it.

The metadata says what the policy expects (observation layout, version and
digest), how its action is scaled, its model step, the monitor's alpha and
m, the SHA-256 of the .pt it belongs to, and where it came from (algorithm,
config, metrics, source commit). Loading refuses a file whose layout,
scaling or weights do not match, with an error that names the file and the
field.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..core.action import ActionScaling
from ..core.observation import OBS_DIM, layout_description

METADATA_FORMAT = 1
REQUIRED_KEYS = (
    "format",
    "name",
    "observation",
    "action_scaling",
    "model_step",
    "monitor",
    "algorithm",
    "weights_sha256",
)
# What a passenger car's actuators can be asked for: a scaling beyond these is a broken file, not a policy.
STEER_SCALE_MAX = 0.6  # rad, front wheel
ACCEL_RANGE_LIMITS = (-6.0, 3.0)  # m/s^2
OUTPUT_TOLERANCE = 1e-3  # a tanh-squashed action is in [-1, 1]; beyond it by more than this, the module is broken


class PolicyError(ValueError):
    """A policy file or its metadata is unusable; the message says what and where."""


@dataclass(frozen=True)
class PolicyMetadata:
    name: str
    algorithm: str
    model_step: float
    alpha: float
    m: int
    scaling: ActionScaling
    raw: dict


def _paths(path: str | Path) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix in (".pt", ".json"):
        p = p.with_suffix("")
    return p.with_suffix(".pt"), p.with_suffix(".json")


def parse_metadata(meta: dict, where: str) -> PolicyMetadata:
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise PolicyError(f"{where}: metadata lacks {', '.join(missing)}")
    if meta["format"] != METADATA_FORMAT:
        raise PolicyError(f"{where}: metadata format {meta['format']!r}, this build reads {METADATA_FORMAT}")
    ours = layout_description()
    obs = meta["observation"]
    if not isinstance(obs, dict):
        raise PolicyError(f"{where}: observation must be an object")
    for key in ("version", "dim", "digest"):
        if obs.get(key) != ours[key]:
            raise PolicyError(
                f"{where}: observation {key} is {obs.get(key)!r}, the controller's layout has {ours[key]!r}; "
                "the policy was trained on another observation layout and cannot be used"
            )
    try:
        scaling = ActionScaling(**meta["action_scaling"])
        step = float(meta["model_step"])
        alpha, m = float(meta["monitor"]["alpha"]), int(meta["monitor"]["m"])
    except (TypeError, KeyError, ValueError) as exc:
        raise PolicyError(f"{where}: bad action_scaling/model_step/monitor: {exc}") from None
    if not (0.01 <= step <= 1.0 and 0.0 < alpha <= 1.0 and 1 <= m <= 20):
        raise PolicyError(f"{where}: model_step {step}, alpha {alpha} or m {m} out of range")
    _check_scaling(scaling, where)
    return PolicyMetadata(str(meta["name"]), str(meta["algorithm"]), step, alpha, m, scaling, meta)


def _check_scaling(scaling: ActionScaling, where: str) -> None:
    lo, hi = scaling.accel_range
    if not 0.0 < scaling.steer_scale <= STEER_SCALE_MAX:
        raise PolicyError(
            f"{where}: action_scaling.steer_scale {scaling.steer_scale} must be in (0, {STEER_SCALE_MAX}] rad"
        )
    if not scaling.accel_scale > 0.0:
        raise PolicyError(f"{where}: action_scaling.accel_scale {scaling.accel_scale} must be positive")
    if not (ACCEL_RANGE_LIMITS[0] <= lo and hi <= ACCEL_RANGE_LIMITS[1]):
        raise PolicyError(
            f"{where}: action_scaling.accel_scale/accel_offset give [{lo:g}, {hi:g}] m/s^2, "
            f"outside [{ACCEL_RANGE_LIMITS[0]:g}, {ACCEL_RANGE_LIMITS[1]:g}]"
        )


def weights_digest(pt: Path) -> str:
    return hashlib.sha256(pt.read_bytes()).hexdigest()


def output_usable(a0: float, a1: float) -> bool:
    """A finite action within the squashed range: anything else means a broken module, never a command."""
    return all(math.isfinite(v) and abs(v) <= 1.0 + OUTPUT_TOLERANCE for v in (a0, a1))


class LoadedPolicy:
    """A loaded policy: obs (41 scaled numbers) -> normalised action in [-1, 1]^2."""

    def __init__(self, module: torch.jit.ScriptModule, metadata: PolicyMetadata, path: Path) -> None:
        self.module = module
        self.metadata = metadata
        self.path = path

    @torch.inference_mode()
    def act(self, obs: np.ndarray) -> tuple[float, float]:
        out = self.module(torch.from_numpy(np.asarray(obs, dtype=np.float32)).unsqueeze(0))
        a = out[0]
        return float(a[0]), float(a[1])


def load_policy(path: str | Path) -> LoadedPolicy:
    """Load NAME.pt with NAME.json beside it, or raise PolicyError saying what is wrong."""
    pt, js = _paths(path)
    if not pt.is_file():
        raise PolicyError(f"{pt}: policy file not found")
    if not js.is_file():
        raise PolicyError(f"{js}: metadata file not found (every policy needs NAME.json beside NAME.pt)")
    try:
        meta = json.loads(js.read_text())
    except json.JSONDecodeError as exc:
        raise PolicyError(f"{js}: not valid JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise PolicyError(f"{js}: metadata must be a JSON object")
    metadata = parse_metadata(meta, str(js))
    if meta["weights_sha256"] != (digest := weights_digest(pt)):
        raise PolicyError(
            f"{js}: weights_sha256 is {meta['weights_sha256']!r} but {pt.name} hashes to {digest!r}: "
            "the weights are not the ones this metadata describes"
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            module = torch.jit.load(str(pt), map_location="cpu")
    except Exception as exc:  # torch raises RuntimeError/ValueError/zip errors for bad files
        raise PolicyError(f"{pt}: not a loadable TorchScript file: {exc}") from None
    module.eval()
    policy = LoadedPolicy(module, metadata, pt)
    try:
        with torch.inference_mode():
            for _ in range(3):  # also warms the JIT up, so the first decisions are not slow
                out = module(torch.zeros(1, OBS_DIM))
    except Exception as exc:
        raise PolicyError(f"{pt}: the module does not map a [1, {OBS_DIM}] observation to an action: {exc}") from None
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (1, 2):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise PolicyError(f"{pt}: the module returns {shape} for a [1, {OBS_DIM}] observation; an action is [1, 2]")
    if not output_usable(float(out[0, 0]), float(out[0, 1])):
        raise PolicyError(
            f"{pt}: the module returns {out[0].tolist()} on a zero observation; an action is finite and in [-1, 1]"
        )
    return policy


def source_commit() -> str:
    """The git commit of the working tree that produced a policy ('unknown' outside git)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


def save_policy(
    module: torch.nn.Module,
    out: str | Path,
    *,
    name: str,
    algorithm: str,
    alpha: float,
    m: int,
    scaling: ActionScaling,
    model_step: float = 0.1,
    config: dict | None = None,
    metrics: dict | None = None,
) -> Path:
    """Script `module` and write NAME.pt + NAME.json; returns the .pt path."""
    _check_scaling(scaling, "save_policy")
    pt, js = _paths(out)
    pt.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = torch.jit.script(module.eval())
        scripted.save(str(pt))
    meta = {
        "format": METADATA_FORMAT,
        "name": name,
        "algorithm": algorithm,
        "observation": layout_description(),
        "action_scaling": scaling.to_dict(),
        "model_step": model_step,
        "monitor": {"alpha": alpha, "m": m},
        "config": config or {},
        "metrics": metrics or {},
        "source_commit": source_commit(),
        "weights_sha256": weights_digest(pt),
    }
    js.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return pt
