"""Reference paths of the ego entering from the south, and the tracking query.

Each path is 40 m straight, a cubic Bezier through the junction, 40 m
straight; one per exit lane of each movement (9 in all). Paths are sampled
every `SPACING` metres; the tracking query projects onto the tangent at the
nearest sample, which is exact to second order in the spacing.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from .geometry import JUNCTION_HALF, LANE_OFFSETS, MOVEMENTS, wrap_angle

EGO_APPROACH = "south"  # every reference path enters from there
SPACING = 0.1
STRAIGHT_LENGTH = 40.0
TARGET_SPEED = 8.0  # m/s, the paper's v_target


@dataclass(frozen=True)
class ReferencePath:
    movement: str
    exit_lane: int
    points: np.ndarray  # [N, 2] x, y
    heading: np.ndarray  # [N] rad
    curvature: np.ndarray  # [N] 1/m
    s: np.ndarray  # [N] arc length from the start, m

    @property
    def index(self) -> int:
        return path_index(self.movement, self.exit_lane)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def junction_entry_s(self) -> float:
        """Arc length where the path enters the junction (y = -25)."""
        return STRAIGHT_LENGTH

    def point_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at arc length s, clamped to the path."""
        i = int(np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1))
        return float(self.points[i, 0]), float(self.points[i, 1]), float(self.heading[i])


def path_index(movement: str, exit_lane: int) -> int:
    if movement not in MOVEMENTS or exit_lane not in (0, 1, 2):
        raise ValueError(f"no reference path for movement={movement!r} exit_lane={exit_lane!r}")
    return MOVEMENTS.index(movement) * 3 + exit_lane


def _bezier_controls(movement: str, exit_lane: int) -> np.ndarray:
    j = JUNCTION_HALF
    end = LANE_OFFSETS[exit_lane]
    if movement == "left":
        x0 = LANE_OFFSETS[0]
        return np.array([(x0, -j), (x0, -j + 50 / 3), (-j + 50 / 3, end), (-j, end)])
    if movement == "straight":
        x0 = LANE_OFFSETS[1]
        return np.array([(x0, -j), (x0, -j + 50 / 3), (end, j - 50 / 3), (end, j)])
    x0 = LANE_OFFSETS[2]
    return np.array([(x0, -j), (x0, -j + 50 / 5), (j - 50 / 5, -end), (j, -end)])


def _resample(polyline: np.ndarray, spacing: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_new = np.arange(0.0, s[-1] + 1e-9, spacing)
    if s[-1] - s_new[-1] > 1e-6:
        s_new = np.append(s_new, s[-1])
    return np.stack([np.interp(s_new, s, polyline[:, 0]), np.interp(s_new, s, polyline[:, 1])], axis=1)


def _build(movement: str, exit_lane: int) -> ReferencePath:
    ctrl = _bezier_controls(movement, exit_lane)
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    curve = ((1 - t) ** 3) * ctrl[0] + 3 * ((1 - t) ** 2) * t * ctrl[1] + 3 * (1 - t) * t**2 * ctrl[2] + t**3 * ctrl[3]
    start_dir = (ctrl[1] - ctrl[0]) / np.linalg.norm(ctrl[1] - ctrl[0])
    end_dir = (ctrl[3] - ctrl[2]) / np.linalg.norm(ctrl[3] - ctrl[2])
    lead = ctrl[0] - start_dir * STRAIGHT_LENGTH
    tail = ctrl[3] + end_dir * STRAIGHT_LENGTH
    polyline = np.concatenate([[lead], curve, [tail]])
    pts = _resample(polyline, SPACING)
    d = np.gradient(pts, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    ds = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    curvature = np.gradient(np.unwrap(heading), s)
    return ReferencePath(movement, exit_lane, pts, heading, curvature, s)


@lru_cache(maxsize=1)
def reference_paths() -> tuple[ReferencePath, ...]:
    """The 9 reference paths, ordered left 0..2, straight 0..2, right 0..2."""
    return tuple(_build(m, lane) for m in MOVEMENTS for lane in range(3))


def get_path(movement: str, exit_lane: int) -> ReferencePath:
    return reference_paths()[path_index(movement, exit_lane)]


class PathTracker:
    """Batched tracking errors against the 9 paths (torch, differentiable in x, y, phi).

    Paths are stacked and padded with their last sample so one gather serves a
    batch whose elements follow different routes. The nearest sample is found
    coarse to fine: the nearest of every `COARSE`-th sample, then the nearest
    within `COARSE` samples of it either way. That is the global nearest for
    any point closer to its path than the path's tightest radius (15.6 m, the
    right turn), which every point on the road is, at a tenth of the work.
    """

    COARSE = 16

    def __init__(self, dtype: torch.dtype = torch.float32) -> None:
        paths = reference_paths()
        n = max(len(p.s) for p in paths)

        def pad(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a, np.repeat(a[-1:], n - len(a), axis=0)])

        self.n = n
        self.points = torch.tensor(np.stack([pad(p.points) for p in paths]), dtype=dtype)
        self.heading = torch.tensor(np.stack([pad(p.heading) for p in paths]), dtype=dtype)
        self.s = torch.tensor(np.stack([pad(p.s) for p in paths]), dtype=dtype)
        self.length = torch.tensor([p.length for p in paths], dtype=dtype)
        self._coarse = self.points[:, :: self.COARSE].contiguous()  # [9, n / COARSE, 2]
        self._flat_points = self.points.reshape(-1, 2)  # sample k of path p at p * n + k
        self._flat_heading, self._flat_s = self.heading.reshape(-1), self.s.reshape(-1)
        self._window = torch.arange(-self.COARSE, self.COARSE + 1)

    def nearest_index(self, x: torch.Tensor, y: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
        """Index of the nearest path sample: [..., 1] (`path` broadcast to x's shape, long)."""
        coarse = self._coarse[path]  # [..., n / COARSE, 2]
        d2 = (x.unsqueeze(-1) - coarse[..., 0]) ** 2 + (y.unsqueeze(-1) - coarse[..., 1]) ** 2
        window = (d2.argmin(dim=-1, keepdim=True) * self.COARSE + self._window).clamp(0, self.n - 1)  # [..., W]
        pts = self._flat_points[path.unsqueeze(-1) * self.n + window]  # [..., W, 2]
        d2 = (x.unsqueeze(-1) - pts[..., 0]) ** 2 + (y.unsqueeze(-1) - pts[..., 1]) ** 2
        return window.gather(-1, d2.argmin(dim=-1, keepdim=True))

    def track(self, x: torch.Tensor, y: torch.Tensor, phi: torch.Tensor, path: torch.Tensor | int):
        """Lateral error (m, positive left of the path), heading error (rad), arc length s (m)."""
        # A traced input stays an input
        path = (path if isinstance(path, torch.Tensor) else torch.tensor(path)).long().expand(x.shape)
        flat = (path.unsqueeze(-1) * self.n + self.nearest_index(x, y, path)).squeeze(-1)
        nearest = self._flat_points[flat]  # [..., 2]
        ex, ey = x - nearest[..., 0], y - nearest[..., 1]
        th = self._flat_heading[flat]
        lateral = torch.cos(th) * ey - torch.sin(th) * ex
        along = torch.cos(th) * ex + torch.sin(th) * ey
        s = self._flat_s[flat] + along
        return lateral, wrap_angle(phi - th), s
