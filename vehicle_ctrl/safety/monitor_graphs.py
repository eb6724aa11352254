"""The monitor's two graphs, traced or compiled: one action's check, and the whole grid with the choice made inside.

A compiled graph returns one flat tensor; `GridChoice` names the grid's fourteen numbers.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch

if TYPE_CHECKING:
    from .monitor import GcbfMonitor

# m: soft replacements within this of the least centre-line violation count as equal, so the one closest to the
# policy is taken. Without it the least violation was always the hardest braking (less travel, less depth), and a car
# stopped at the line never moved again (left_1).
SOFT_SLACK = 0.05


class ActionCheck(torch.nn.Module):
    """The monitor's full check of one action [1, 2]: its worst margin and worst constraint index [2].

    Inputs as `GcbfMonitor.margins`, the ego's route descriptor [2] included (NaN: none).

    The pass most decisions take; only when it fails is the grid evaluated
    (`GridEvaluation`), so a replaced decision costs both (bench/decision.py).
    """

    def __init__(self, monitor: GcbfMonitor) -> None:
        super().__init__()
        self.monitor = monitor

    def forward(
        self,
        ego: torch.Tensor,
        action: torch.Tensor,
        vehicles: torch.Tensor,
        routes: torch.Tensor,
        ego_route: torch.Tensor,
    ) -> torch.Tensor:
        worst, which = self.monitor.margins(ego, action, vehicles, routes, ego_route)[0][0].max(dim=-1)
        return torch.stack([worst, which.to(worst.dtype)])


class GridChoice(NamedTuple):
    """The fourteen numbers `GridEvaluation` returns, by name (a compiled graph returns a flat tensor)."""

    n_pass: float
    rep_k: float
    rep_margin: float
    rep_worst: float
    n_hard: float
    soft_k: float
    soft_margin: float
    soft_worst: float
    fallback_k: float
    fallback_margin: float
    fallback_worst: float
    yield_k: float
    yield_margin: float
    yield_worst: float

    @classmethod
    def of(cls, out: torch.Tensor) -> GridChoice:
        return cls._make(out.tolist())

    @property
    def replacement(self) -> tuple[float, float, float]:
        return self.rep_k, self.rep_margin, self.rep_worst

    @property
    def soft(self) -> tuple[float, float, float]:
        return self.soft_k, self.soft_margin, self.soft_worst

    @property
    def fallback(self) -> tuple[float, float, float]:
        return self.fallback_k, self.fallback_margin, self.fallback_worst

    @property
    def yielding(self) -> tuple[float, float, float]:
        return self.yield_k, self.yield_margin, self.yield_worst


class GridEvaluation(torch.nn.Module):
    """The grid's evaluation and the choice in one unit, traced or compiled: the loop reads fourteen numbers back.

    Input `target` [1, 2]: the action a replacement should be closest to (in
    normalised action units); the others as `GcbfMonitor.margins`. Output [14]: grid candidates passing; the
    replacement (grid index, margin, worst constraint): the passing candidate
    closest to the target; candidates keeping every hard constraint; the soft
    replacement (the same three, with the centre-line margin): of those, the
    one closest to the target within `SOFT_SLACK` of the least centre-line
    violation; the fallback (the same three): the braking candidate with the
    least hard violation among those whose stop stays clear of the road edge
    (among all when none does); the yield (the same three, with the hard clearance
    margin): of the braking candidates that stay clear, the one steering
    closest to the target (its margin > 0 when none stays clear). Ties go to
    the lowest grid index.
    """

    def __init__(self, monitor: GcbfMonitor) -> None:
        super().__init__()
        self.monitor = monitor

    def forward(
        self,
        ego: torch.Tensor,
        target: torch.Tensor,
        vehicles: torch.Tensor,
        routes: torch.Tensor,
        ego_route: torch.Tensor,
    ) -> torch.Tensor:
        m = self.monitor
        full, clear = m.margins(ego, m.grid, vehicles, routes, ego_route)
        soft = m.soft_columns
        grid_margin, which = full.max(dim=-1)
        grid_which = which.to(grid_margin.dtype)
        n_hard = full.shape[-1] - soft
        hard_margin, hard_which = full[:, :n_hard].max(dim=-1)
        clear_margin, clear_which = clear[m.brake_rows, :n_hard].max(dim=-1)
        steer_gap = (m.grid[m.brake_rows, 0] - target[0, 0]).abs()
        y = torch.where(clear_margin <= 0.0, steer_gap, torch.full_like(steer_gap, math.inf)).argmin()
        passing = grid_margin <= 0.0
        gap = (((m.grid - target[0]) * m.norm) ** 2).sum(-1)
        k = torch.where(passing, gap, torch.full_like(grid_margin, math.inf)).argmin()
        # None passes: of those that keep every hard constraint, the nearest within SOFT_SLACK of the least soft
        # violation.
        soft_margin = full[:, n_hard:].max(dim=-1).values if soft else torch.zeros_like(grid_margin)
        hard_ok = hard_margin <= 0.0
        best_soft = torch.where(hard_ok, soft_margin, torch.full_like(grid_margin, math.inf)).min()
        near_best = hard_ok & (soft_margin <= best_soft + SOFT_SLACK)
        ks = torch.where(near_best, gap, torch.full_like(grid_margin, math.inf)).argmin()
        # The fallback keeps the road while a braking candidate can: the edge is known, a vehicle's overlap predicted.
        brake_hard = hard_margin[m.brake_rows]
        if soft:  # the road edge: the two hard columns before the centre line's
            keeps_road = clear[m.brake_rows, n_hard - 2 : n_hard].max(dim=-1).values <= 0.0
            brake_hard = torch.where(keeps_road | ~keeps_road.any(), brake_hard, torch.full_like(brake_hard, math.inf))
        fb = m.brake_rows[brake_hard.argmin()]
        return torch.stack(
            [
                passing.sum().to(grid_margin.dtype),
                k.to(grid_margin.dtype),
                grid_margin[k],
                grid_which[k],
                hard_ok.sum().to(grid_margin.dtype),
                ks.to(grid_margin.dtype),
                soft_margin[ks],
                grid_which[ks],
                fb.to(grid_margin.dtype),
                hard_margin[fb],
                hard_which[fb].to(grid_margin.dtype),
                m.brake_rows[y].to(grid_margin.dtype),
                clear_margin[y],
                clear_which[y].to(grid_margin.dtype),
            ]
        )
