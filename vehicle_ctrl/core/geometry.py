"""Intersection geometry in the intersection frame.

Origin at the junction centre, x east, y north, metres; headings from +x,
counter-clockwise, radians. Two-way six-lane roads, right-hand traffic.
Every function is pure torch and batched over leading dimensions.
"""

from __future__ import annotations

import math

import torch

LANE_WIDTH = 3.75
LANES_PER_DIRECTION = 3
ROAD_HALF_WIDTH = LANE_WIDTH * LANES_PER_DIRECTION  # 11.25 m: centre line to road edge
JUNCTION_HALF = 25.0  # the junction is the square |x|, |y| <= 25
ARM_LENGTH = 100.0  # approach/exit edges, from the junction border outwards
# The junction corners are cut from (+-11.25, +-25) to (+-25, +-11.25): |x| + |y| <= 36.25.
CORNER_CUT_SUM = ROAD_HALF_WIDTH + JUNCTION_HALF
LANE_SPEED = 12.0

# Lane offsets from the centre line, innermost first: 1.875, 5.625, 9.375.
LANE_OFFSETS = tuple(LANE_WIDTH * (i + 0.5) for i in range(LANES_PER_DIRECTION))

MOVEMENTS = ("left", "straight", "right")
# Each incoming lane carries one movement: innermost left, middle straight, outer right.
MOVEMENT_LANE = {"left": 0, "straight": 1, "right": 2}
APPROACHES = ("south", "east", "north", "west")
# Heading of traffic arriving from each approach (driving towards the centre).
APPROACH_HEADING = {"south": math.pi / 2, "east": math.pi, "north": -math.pi / 2, "west": 0.0}


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap to (-pi, pi], differentiable almost everywhere."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def exit_heading(approach: str, movement: str) -> float:
    """Heading after the movement: a left turn adds +90 deg, a right turn -90 deg."""
    turn = {"left": math.pi / 2, "straight": 0.0, "right": -math.pi / 2}[movement]
    return math.atan2(math.sin(APPROACH_HEADING[approach] + turn), math.cos(APPROACH_HEADING[approach] + turn))


def _rotation_from_south(approach: str) -> float:
    """Angle that rotates the south approach onto the given approach."""
    return APPROACH_HEADING[approach] - APPROACH_HEADING["south"]


def rotate_xy(x: float, y: float, angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * x - s * y, s * x + c * y


def lane_point(approach: str, lane: int, distance_from_centre: float, incoming: bool = True) -> tuple[float, float]:
    """A point on a lane centre line.

    `distance_from_centre` is measured along the road from the junction centre;
    incoming lanes lie right of the centre line for traffic driving in, the
    outgoing lanes of the same arm left of it.
    """
    offset = LANE_OFFSETS[lane]
    # South arm: incoming traffic drives north at x = +offset, y = -distance.
    x, y = (offset, -distance_from_centre) if incoming else (-offset, -distance_from_centre)
    return rotate_xy(x, y, _rotation_from_south(approach))


def inside_road(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """True where (x, y) lies on the paved area: the two crossing roads and the cut junction."""
    ax, ay = x.abs(), y.abs()
    on_ns_road = ax <= ROAD_HALF_WIDTH
    on_ew_road = ay <= ROAD_HALF_WIDTH
    in_junction = (ax <= JUNCTION_HALF) & (ay <= JUNCTION_HALF) & (ax + ay <= CORNER_CUT_SUM)
    return on_ns_road | on_ew_road | in_junction


def _road_edge_segments() -> torch.Tensor:
    """[12, 4] (x0, y0, x1, y1): the road edges of one quadrant (north-east), mirrored to all four."""
    far = JUNCTION_HALF + ARM_LENGTH
    w, j = ROAD_HALF_WIDTH, JUNCTION_HALF
    quadrant = [((w, far), (w, j)), ((w, j), (j, w)), ((j, w), (far, w))]
    segments = []
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        for (x0, y0), (x1, y1) in quadrant:
            segments.append((sx * x0, sy * y0, sx * x1, sy * y1))
    return torch.tensor(segments, dtype=torch.float64)


ROAD_EDGE_SEGMENTS = _road_edge_segments()


def _edge_terms(segments: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Per segment: start (x, y), direction (dx, dy) and 1 / |direction|^2."""
    ax, ay = segments[:, 0], segments[:, 1]
    dx, dy = segments[:, 2] - ax, segments[:, 3] - ay
    return ax, ay, dx, dy, 1.0 / (dx * dx + dy * dy)


# Precomputed per dtype: a traced graph then holds them as constants, not as ops.
_EDGE_TERMS = {dtype: _edge_terms(ROAD_EDGE_SEGMENTS.to(dtype)) for dtype in (torch.float64, torch.float32)}


def road_edge_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Signed distance to the nearest road edge: positive on the road, negative off it.

    All 12 edge segments in one batched pass (few torch ops: this runs in the
    monitor's hot path).
    """
    terms = _EDGE_TERMS.get(x.dtype) or _edge_terms(ROAD_EDGE_SEGMENTS.to(x.dtype))
    ax, ay, dx, dy, inv_len2 = terms
    px, py = x.unsqueeze(-1) - ax, y.unsqueeze(-1) - ay
    t = ((px * dx + py * dy) * inv_len2).clamp(0.0, 1.0)
    d = torch.hypot(px - t * dx, py - t * dy).amin(dim=-1)
    return torch.where(inside_road(x, y), d, -d)


def in_junction(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return (x.abs() <= JUNCTION_HALF) & (y.abs() <= JUNCTION_HALF)


def centre_line_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Signed distance to the centre line of the arm (x, y) is on, positive on the side of a car from the south.

    That car comes in on the east half of the south arm and leaves on the
    right-hand half of its exit arm (north: east half; west: north half;
    east: south half). Inside the junction square there is no centre line:
    1e3 there.
    """
    on_ns_arm = x.abs() <= JUNCTION_HALF
    d = torch.where(on_ns_arm, x, torch.where(x < 0, y, -y))
    return torch.where(in_junction(x, y), torch.full_like(x, 1e3), d)
