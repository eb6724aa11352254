"""One twin session: the SUMO world, the ego poses it is sent, and the traffic messages it emits.

Transport-free, so the ZeroMQ service and the in-process case runner share it.
Ego messages out of order or malformed are counted and ignored (a
restarted controller's poses are taken once the old stream has been silent
for `resync_after`: `twin_link.sequence`); when no fresh ego pose has
arrived for `ego_timeout`, the ego is held where it was and the published
traffic says `valid: false, reason: "no_ego_pose"`.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from vehicle_ctrl.twin_link import schema
from vehicle_ctrl.twin_link.schema import EgoPose, SchemaError
from vehicle_ctrl.twin_link.sequence import OUT_OF_ORDER, SequenceGate
from vehicle_ctrl.world.cases import Case
from vehicle_ctrl.world.sumo_world import SumoWorld, WorldConfig


@dataclass(frozen=True)
class SessionConfig:
    ego_timeout: float = 0.5  # s without an ego pose before the traffic is flagged invalid
    resync_after: float = 0.5  # s without an accepted pose before an older sequence number starts a new stream
    seed: int = 0
    world: WorldConfig = WorldConfig()


class TwinSession:
    def __init__(self, config: SessionConfig = SessionConfig(), case: Case | None = None) -> None:
        self.config = config
        self.case = case
        self.world = SumoWorld(config.world)
        self.world.reset(seed=config.seed, case=case)
        self.seq = 0
        self.counts: Counter[str] = Counter()
        self._ego: EgoPose | None = None
        self._ego_rx_time: float | None = None
        self._ego_route: tuple[str, int] | None = None
        self._gate = SequenceGate(config.resync_after)

    def close(self) -> None:
        self.world.close()

    def on_ego_message(self, data: bytes, now: float) -> bool:
        """Take one raw ego message; returns whether it was accepted."""
        try:
            pose = schema.decode_ego(data)
        except SchemaError:
            self.counts["ego_malformed"] += 1
            return False
        return self.on_ego_pose(pose, now)

    def on_ego_pose(self, pose: EgoPose, now: float) -> bool:
        if self.case is not None and (pose.route, pose.exit_lane) != (self.case.route, self.case.exit_lane):
            self.counts["ego_wrong_route"] += 1
            return False
        verdict = self._gate.check(pose.seq, now, newer=self._ego is None or pose.stamp >= self._ego.stamp)
        self.counts[f"ego_{verdict}"] += 1
        if verdict == OUT_OF_ORDER:
            return False
        self._ego, self._ego_rx_time = pose, now
        return True

    def ego_fresh(self, now: float) -> bool:
        return self._ego_rx_time is not None and now - self._ego_rx_time <= self.config.ego_timeout

    def advance(self, now: float, stamp: float) -> bytes:
        """Place the ego (if fresh), step SUMO once, return the encoded traffic message."""
        fresh = self.ego_fresh(now)
        if self._ego is not None:
            route = (self._ego.route, self._ego.exit_lane)
            if route != self._ego_route:
                self.world.add_ego(*route)
                self._ego_route = route
            self.world.place_ego(self._ego.x, self._ego.y, self._ego.phi, self._ego.v if fresh else 0.0)
        self.world.step()
        self.seq += 1
        reason = "" if fresh else ("no_ego_pose" if self._ego is None else "ego_pose_stale")
        return schema.encode_traffic(
            self.seq, self.world.time, stamp, fresh, reason, self.world.light(), self.world.vehicles()
        )
