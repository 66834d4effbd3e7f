"""The monitoring mission of one drone (adapter): vehicle link + zenoh bus + CLBF + the mission logic.

Per sortie: wait until the fleet has agreed an assignment that gives this drone waypoints, arm, take off,
switch to OFFBOARD/GUIDED and answer every position sample with the controller's acceleration towards the
remaining waypoints of the route, avoiding obstacles and the other drones (their poses arrive over zenoh).
Visited waypoints are gossiped as they happen. When the route is done, or the battery flag fires, the drone
flies to the point above its base and lands; after a battery return it recharges on the pad and rejoins the
bidding. The process ends when every waypoint of the mission has been visited and it has landed.

Lockstep: while the fleet is deciding an epoch this drone belongs to, its answer to the current tick is
held until the epoch agrees (bounded by ``AGREE_HOLD_S`` of wall time), so allocation takes no vehicle time.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import time
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Any, overload

from onboard.control.baselines import make_controller
from onboard.control.clbf import Controller
from onboard.control.execution import Execution
from onboard.control.gains import Neighbour
from onboard.control.geometry import Sphere
from onboard.control.reference import RouteParams, WaypointRoute
from onboard.gossip.zenoh_bus import PoseSeen, ZenohBus, open_bus
from onboard.mission.certlog import CertificateLog
from onboard.mission.circle import RunOptions, controlled_state, execution_params, gains_for
from onboard.mission.events import EventLog
from onboard.mission.options import FleetOptions, FleetUnreachableError, inside_fence, route_fence
from onboard.mission.phases import Phase, ReturnReason, WaypointMission
from onboard.mission.plan import energy_model, gossip_mission, start_position
from onboard.mission.supervisor import Supervised, supervise
from onboard.vehicle.link import VehicleLink
from onboard.vehicle.mavtap import open_tap
from onboard.vehicle.telemetry import Sample
from skybid.scenario import DroneSpec, Scenario

HOLD_REAL_TIME_S = 0.1  # vehicle seconds passing during a hold that show the world is not waiting for us
AGREE_HOLD_S = 2.0  # wall seconds a tick answer may be held for an epoch to agree
PROGRESS_PERIOD_S = 0.05  # vehicle seconds between pose/progress reports (20 Hz)
STATUS_PERIOD_S = 1.0  # vehicle seconds between status event lines (phase and charge, for the progress line)
REPORT_POLL_S = 0.005  # wall seconds between looks at the latest sample during take-off and landing
NEIGHBOUR_STALE_S = 0.5  # wall seconds after which a neighbour pose is not used
# ā of a neighbour that does not avoid (autopilot take-off or landing, on the ground, operator): the
# acceleration it may have towards us, which the barrier keeps margin for (ā/(γ1γ2) ≈ 0.3 m at rest). The
# simulated autopilot's LAND brakes a 2 m/s drift at about 3.5 m/s², but rarely straight at a neighbour.
NON_AVOIDING_ACC_M_S2 = 1.5
FLEET_POLL_S = 0.05  # wall seconds between looks at the liveliness view while waiting for the fleet



@dataclass(slots=True)
class _Pose:
    pos_enu_m: tuple[float, float, float]
    vel_enu_m_s: tuple[float, float, float]
    wall_s: float


def neighbours_from_poses(poses: Mapping[int, PoseSeen], own_id: int, now_wall_s: float) -> list[Neighbour]:
    """The other drones as the barrier sees them: fresh poses only. A neighbour whose own filter does not
    fly it (take-off, landing, ground, operator) takes no half of the separation: we keep all of it, with a
    margin for its acceleration."""
    out = []
    for drone_id, pose in poses.items():
        if drone_id != own_id and now_wall_s - pose.wall_s < NEIGHBOUR_STALE_S:
            out.append(Neighbour(pose.pos_enu_m, pose.vel_enu_m_s, drone_id, reciprocal=pose.avoiding,
                                 acc_bound_m_s2=0.0 if pose.avoiding else NON_AVOIDING_ACC_M_S2))
    return out


def _charge_ah(link: VehicleLink, drone: DroneSpec) -> float:
    b = link.state.battery
    if b is None or b.soc_frac is None:
        return drone.battery_capacity_ah * drone.initial_soc_frac
    return b.soc_frac * drone.battery_capacity_ah


class MissionRunner:
    """The mission runner: one drone's route mission in a fleet, from waiting for tasks to the last landing."""

    def __init__(self, link: VehicleLink, bus: ZenohBus, scenario: Scenario, drone: DroneSpec, options: RunOptions,
                 log: EventLog, fleet: FleetOptions = FleetOptions()) -> None:
        self.link = link
        self.fleet = fleet
        self.bus = bus
        self.scenario = scenario
        self.drone = drone
        self.options = options
        self.log = log
        m = scenario.mission
        self.waypoints = {w.waypoint_id: w.pos_enu_m for w in m.waypoints}
        self.all_ids = set(self.waypoints)
        self.logic = WaypointMission(drone.drone_id, drone.base_enu_m, self.waypoints, energy_model(scenario, drone),
                                     cruise_alt_m=m.takeoff_alt_m, visit_radius_m=m.visit_radius_m, rebid=m.rebid,
                                     recharge_time_s=m.recharge_time_s, has_charger=drone.charge_time_s > 0)
        self.obstacles = [Sphere(o.center_enu_m, o.radius_m) for o in scenario.obstacles]
        gains = gains_for(scenario, drone, options)
        # Bend the reference around static obstacles only: bending around other drones from their gossiped
        # 20 Hz poses made the reference jump and the command chatter between its limits (a drone fell in
        # fleet-10x100); the agent barrier rows still keep the separation.
        self.gains = dataclasses.replace(gains, bypass=dataclasses.replace(gains.bypass, agents=False))
        self.fence = route_fence(drone.base_enu_m, m.takeoff_alt_m, fleet.max_alt_m, fleet.fence_radius_m)
        self.controller: Controller = make_controller(options.controller.value, self.gains, fence=self.fence)
        self.outside_fence_logged: set[int] = set()
        self.sorties = 0
        self.left = False
        self.route_params = RouteParams(cruise_m_s=m.cruise_speed_m_s)
        self.epoch_seen = -1
        self.route_flown: tuple[tuple[float, float, float], ...] = ()
        self.last_report_t = -math.inf
        self.last_status_t = -math.inf
        self.avoiding = False  # the barrier filter is flying the vehicle now (gossiped with the pose)
        self.visit_log: list[dict[str, Any]] = []
        self.soc_log: list[tuple[float, float]] = []
        self.return_positions: list[list[float]] = []
        self.awaiting_epoch_after: int | None = None  # set by our own release/leave/rejoin requests
        self.certs = (CertificateLog(options.out_dir / "certificates.csv", len(self.obstacles))
                      if options.out_dir else None)

    # -- frames -----------------------------------------------------------------------------------------
    @overload
    def in_fleet_frame(self, sample: Sample) -> Sample: ...

    @overload
    def in_fleet_frame(self, sample: None) -> None: ...

    def in_fleet_frame(self, sample: Sample | None) -> Sample | None:
        """A vehicle-frame sample in the fleet's frame (``--origin``: a translation; identity by default)."""
        off = self.fleet.frame_offset_m
        if sample is None or off == (0.0, 0.0, 0.0):
            return sample
        p = sample.pos_enu_m
        return dataclasses.replace(sample, pos_enu_m=(p[0] + off[0], p[1] + off[1], p[2] + off[2]))

    # -- fleet state ------------------------------------------------------------------------------------
    def fleet_visited(self) -> set[int]:
        return set(self.bus.core.visited) | set(self.logic.visited)

    def neighbours(self) -> list[Neighbour]:
        return neighbours_from_poses(self.bus.poses, self.drone.drone_id, self.bus.pose_clock())

    async def hold_for_decisions(self) -> None:
        """Lockstep hook: hold this tick's answer while the fleet decides an epoch that concerns us (bounded),
        so that allocation takes no vehicle time."""
        bus = self.bus
        hold_s = self.fleet.agree_hold_s if self.fleet.agree_hold_s is not None else AGREE_HOLD_S
        deadline = time.monotonic() + hold_s
        held_at_s = self.link.state.vehicle_time_s
        while time.monotonic() < deadline:
            now_s = self.link.state.vehicle_time_s
            if held_at_s is not None and now_s is not None and now_s - held_at_s > HOLD_REAL_TIME_S:
                # The vehicle's clock runs on while we hold: not a lockstep world, but real time (or a real
                # autopilot), where a held setpoint stream trips the offboard-loss failsafe. Stop holding.
                self.awaiting_epoch_after = None
                return
            pending = self.awaiting_epoch_after
            agreement = bus.agreement
            if pending is not None and agreement is not None and agreement.epoch > pending:
                self.awaiting_epoch_after = None
                pending = None
            if pending is None and not bus.deciding:
                return
            await bus.wait_agreed(0.02)
        self.awaiting_epoch_after = None

    def request_epoch(self) -> None:
        agreement = self.bus.agreement
        self.awaiting_epoch_after = agreement.epoch if agreement is not None else -1

    def take_agreement(self) -> bool:
        """Adopt the latest agreed epoch's route for this drone; True if it changed."""
        agreement = self.bus.agreement
        if agreement is None or agreement.epoch == self.epoch_seen:
            return False
        self.epoch_seen = agreement.epoch
        try:
            route = agreement.result.assignment.route_of(self.drone.drone_id)
        except KeyError:
            route = ()
        for w in agreement.record.inputs.instance.waypoints:
            if w.waypoint_id not in self.waypoints:  # announced by the ground bridge or a peer (TaskAnnounce)
                self.waypoints[w.waypoint_id] = w.pos_enu_m
                self.logic.add_waypoints({w.waypoint_id: w.pos_enu_m})
                self.all_ids.add(w.waypoint_id)
        self.logic.assign(tuple(route))
        t = self.link.state.vehicle_time_s
        self.log("assignment", t, epoch=agreement.epoch, route=list(route), fallback=agreement.fallback,
                 hash=agreement.result.assignment_hash)  # the launcher checks that every drone flew the same
        outside = [w for w in route if w not in self.outside_fence_logged
                   and not inside_fence(self.fence, self.waypoints[w])]
        if outside:
            # The barrier keeps the drone inside; it flies up to the fence and stays there.
            self.outside_fence_logged.update(outside)
            self.log("outside_fence", t, waypoints=outside)
        return True

    # -- the fleet ---------------------------------------------------------------------------------------
    def peers_needed(self) -> int:
        others = len([d for d in self.scenario.drones if d.drone_id != self.drone.drone_id])
        return others if self.fleet.require_peers is None else self.fleet.require_peers

    def peers_alive(self) -> list[int]:
        return sorted(self.bus.core.alive - {self.drone.drone_id})

    async def wait_fleet(self) -> None:
        """Until enough of the fleet is alive on zenoh; `FleetUnreachable` after ``fleet_timeout_s``."""
        need = self.peers_needed()
        deadline = time.monotonic() + self.fleet.fleet_timeout_s
        while len(self.peers_alive()) < need:
            if time.monotonic() > deadline:
                self.log("not_armed", self.link.state.vehicle_time_s, reason="fleet unreachable",
                         peers=self.peers_alive(), needed=need)
                raise FleetUnreachableError(f"{len(self.peers_alive())} of the {need} peers needed are reachable")
            await asyncio.sleep(FLEET_POLL_S)  # the liveliness view changes on zenoh's threads

    def remaining_tasks(self) -> tuple[int, ...]:
        done = self.fleet_visited()
        return tuple(w for w in (*self.logic.route, *self.logic.kept) if w not in done)

    async def leave_fleet(self, reason: str) -> None:
        """Release the remaining tasks and leave the allocation: the others re-bid them at once."""
        if self.left:
            return
        self.left = True
        s = self.in_fleet_frame(self.link.state.sample)
        t = self.link.state.vehicle_time_s
        if s is not None:
            self.last_report_t = -math.inf  # our visits first, so that nobody flies to them again
            self.report(s.time_boot_ms / 1000.0, s.pos_enu_m, s.vel_enu_m_s)
        remaining = self.remaining_tasks()
        if remaining:
            self.bus.release(remaining)
        self.bus.leave()
        self.log("left_fleet", t, reason=reason, released=list(remaining))

    def report_yielded(self) -> None:
        self.avoiding = False  # the operator flies it now
        s = self.in_fleet_frame(self.link.state.sample)
        if s is not None:
            self.report(s.time_boot_ms / 1000.0, s.pos_enu_m, s.vel_enu_m_s)

    # -- the mission ------------------------------------------------------------------------------------
    async def run(self) -> dict[str, Any]:
        link, bus, log = self.link, self.bus, self.log
        # Forming the mesh and agreeing epoch 0 take wall time and no vehicle time: in lockstep the vehicle
        # clock waits for them (every drone of the world is in this phase or opening zenoh, none needs a tick),
        # so that the drones of a run find their vehicles ready at the same vehicle time, run after run.
        with link.holding_clock():
            await self.wait_fleet()
            log("fleet", link.state.vehicle_time_s, peers=self.peers_alive(), needed=self.peers_needed())
            agreement = await bus.wait_agreed(self.fleet.fleet_timeout_s)
        if agreement is None:
            raise RuntimeError("no agreed assignment")
        await link.wait_ready()
        log("ready", link.state.vehicle_time_s)
        self.take_agreement()
        try:
            while self.logic.phase is not Phase.FINISHED or await self.stay_for_tasks():
                if self.logic.phase is Phase.PREFLIGHT:
                    if not await self.wait_for_tasks():
                        break
                    await self.sortie()
                elif self.logic.phase is Phase.CHARGING:
                    await self.charge()
                else:  # pragma: no cover - sortie() ends landed
                    raise RuntimeError(f"unexpected phase {self.logic.phase}")
        finally:
            if self.certs is not None:
                self.certs.close()
        log("finished", link.state.vehicle_time_s, visited=self.logic.visited)
        return self.summary()

    def summary(self) -> dict[str, Any]:
        return {"visited": self.logic.visited, "returns": [
            {"t_s": t, "charge_ah": q, "reason": r.value} for t, q, r in self.logic.returns],
            "visits": self.visit_log, "soc": self.soc_log, "return_positions": self.return_positions}

    async def wait_for_tasks(self) -> bool:
        """On the ground until an agreed route gives this drone waypoints; False when the mission is over."""
        async with contextlib.aclosing(self.link.samples()) as samples:
            async for raw in samples:
                await self.hold_for_decisions()
                self.link.send_position(raw, raw.pos_enu_m)  # stay here (the vehicle's frame)
                sample = self.in_fleet_frame(raw)
                self.report(sample.time_boot_ms / 1000.0, sample.pos_enu_m, sample.vel_enu_m_s)
                self.take_agreement()
                if self.all_ids and self.all_ids <= self.fleet_visited():  # (no tasks yet: wait for some)
                    self.logic.phase = Phase.FINISHED
                    return False
                remaining = [w for w in self.logic.route if w not in self.fleet_visited()]
                if remaining and not self.bus.deciding:
                    return True
        return False

    async def stay_for_tasks(self) -> bool:
        """Every known waypoint is visited: with an idle time-out, stay on the pad (still a member of the
        allocation, so a mission uploaded later is bid for by every drone) until an agreed route gives this
        drone new waypoints (True: PREFLIGHT again) or the time-out passes idle (False: the mission ends)."""
        timeout_s = self.fleet.idle_timeout_s
        if timeout_s is None:
            return False
        link = self.link
        agreement = self.bus.agreement
        if agreement is None or self.drone.drone_id not in agreement.record.members:
            # Left the allocation to recharge and found nothing left on return: ask to be a member again.
            self.request_epoch()
            self.bus.rejoin(start_position(self.scenario, self.drone), _charge_ah(link, self.drone))
        self.log("idle", link.state.vehicle_time_s, timeout_s=timeout_s)
        deadline = time.monotonic() + timeout_s
        async with contextlib.aclosing(link.samples()) as samples:
            async for raw in samples:
                await self.hold_for_decisions()
                link.send_position(raw, raw.pos_enu_m)  # stay here (the vehicle's frame)
                sample = self.in_fleet_frame(raw)
                self.report(sample.time_boot_ms / 1000.0, sample.pos_enu_m, sample.vel_enu_m_s)
                self.take_agreement()
                if [w for w in self.logic.route if w not in self.fleet_visited()] and not self.bus.deciding:
                    self.logic.phase = Phase.PREFLIGHT
                    self.log("new_tasks", link.state.vehicle_time_s, route=list(self.logic.route))
                    return True
                if time.monotonic() >= deadline:
                    break
        return False

    def report(self, t_s: float, pos: tuple[float, float, float], vel: tuple[float, float, float]) -> None:
        if t_s - self.last_report_t < PROGRESS_PERIOD_S:
            return
        self.last_report_t = t_s
        charge = _charge_ah(self.link, self.drone)
        self.bus.publish_pose(int(t_s * 1000), pos, vel, self.avoiding)
        done = self.fleet_visited()  # the current target, not the route's first (already visited) waypoint
        target = next((w for w in self.logic.route if w not in done), None)
        self.bus.report_progress(pos, charge, tuple(self.logic.visited), target)
        soc = charge / self.drone.battery_capacity_ah
        self.soc_log.append((round(t_s, 2), round(soc, 5)))
        if t_s - self.last_status_t >= STATUS_PERIOD_S:
            self.last_status_t = t_s
            self.log("status", t_s, phase=self.logic.phase.value, soc=round(soc, 4))

    @contextlib.asynccontextmanager
    async def _reporting(self) -> AsyncIterator[None]:
        """Keep gossiping pose and progress while a link action (take-off, landing) runs: the other drones
        avoid us from these poses, and an epoch decided meanwhile must see our position and target (a drone
        silent during its take-off was taken for one still on its pad, and lost its target to a rejoiner)."""
        async def loop() -> None:
            self.last_report_t = -math.inf
            while True:
                sample = self.link.state.sample
                if sample is not None:
                    self.report(sample.time_boot_ms / 1000.0, sample.pos_enu_m, sample.vel_enu_m_s)
                await asyncio.sleep(REPORT_POLL_S)

        task = asyncio.create_task(loop())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def sortie(self) -> None:
        link, log = self.link, self.log
        # Never arm unless the vehicle reports healthy and (before the first take-off) the fleet is reachable;
        # later sorties go ahead without peers, which may have finished their part and left.
        if not link.state.ready:
            await link.wait_ready()
        if self.sorties == 0:
            await self.wait_fleet()
        self.sorties += 1
        async with self._reporting():
            await link.arm()
            await link.takeoff(self.scenario.mission.takeoff_alt_m)
        log("takeoff_done", link.state.vehicle_time_s)
        await link.start_offboard()
        self.logic.took_off()
        self.route_flown = ()
        self.avoiding = True
        try:
            await self._fly_route()
        finally:
            self.avoiding = False
        async with self._reporting():
            await link.land(wait_disarmed=True)
        log("landed", link.state.vehicle_time_s)
        self.logic.step(link.state.vehicle_time_s or 0.0, self.drone.base_enu_m, _charge_ah(link, self.drone),
                        self.fleet_visited(), landed=True, all_waypoint_ids=self.all_ids)

    async def _fly_route(self) -> None:
        """The barrier filter flies the vehicle (OFFBOARD/GUIDED) until the route ends above the base."""
        link, log = self.link, self.log
        # Per sortie: the last flight's estimator bias and disturbance are not this one's.
        execution = Execution(execution_params(link.flavor, self.options.response_lag_s))
        async with contextlib.aclosing(link.samples()) as samples:
            async for raw in samples:
                sample = self.in_fleet_frame(raw)  # accelerations are the same in both frames
                t = sample.time_boot_ms / 1000.0
                await self.hold_for_decisions()
                self.take_agreement()
                measured, state, t_control = controlled_state(execution, t, sample)
                step = self.logic.step(t, sample.pos_enu_m, _charge_ah(link, self.drone), self.fleet_visited(),
                                       landed=False, all_waypoint_ids=self.all_ids, vel_enu_m_s=sample.vel_enu_m_s)
                for w in step.visited:
                    self.visit_log.append({"id": w, "t_s": round(t, 3), "position": list(sample.pos_enu_m)})
                    log("visited", t, waypoint=w)
                if step.return_reason is not None:
                    self.return_positions.append(list(sample.pos_enu_m))
                    log("return", t, reason=step.return_reason.value,
                        soc=round(_charge_ah(link, self.drone) / self.drone.battery_capacity_ah, 4))
                    if step.return_reason is ReturnReason.BATTERY and step.release:
                        self.last_report_t = -math.inf  # our visits first: the release's epoch must not re-offer them
                        self.report(t, sample.pos_enu_m, sample.vel_enu_m_s)
                        self.request_epoch()
                        self.bus.release(step.release)
                        log("released", t, waypoints=list(step.release))
                if step.visited or step.return_reason is not None:
                    self.last_report_t = -math.inf  # report now
                self.report(t, sample.pos_enu_m, sample.vel_enu_m_s)
                if step.route_enu_m and step.route_enu_m != self.route_flown:
                    self.route_flown = step.route_enu_m
                    self.controller.set_mission(t_control, state, WaypointRoute(step.route_enu_m, self.route_params),
                                                self.obstacles)
                out = self.controller.step(t_control, state, self.obstacles, self.neighbours())
                link.send_acceleration(sample, execution.command(t, measured.vel_enu_m_s, out.acc_enu_m_s2),
                                       out.yaw_rad)
                if self.certs is not None:
                    ref = out.reference
                    self.certs.write(t, sample.time_boot_ms, measured, ref, out)
                if step.land:
                    break

    async def charge(self) -> None:
        link, log = self.link, self.log
        battery_return = bool(self.logic.returns) and self.logic.returns[-1][2] is ReturnReason.BATTERY
        if battery_return and self.scenario.mission.rebid:
            # No hold for this epoch: it leaves us out, so we never see it agreed as a member, and waiting
            # for it cost the full AGREE_HOLD_S while a lockstep world ran on (22 s of charging skipped).
            self.bus.leave()
        log("charging", link.state.vehicle_time_s, soc=round(_charge_ah(link, self.drone)
                                                           / self.drone.battery_capacity_ah, 4))
        async with contextlib.aclosing(link.samples()) as samples:
            async for raw in samples:
                t = raw.time_boot_ms / 1000.0
                await self.hold_for_decisions()
                link.send_position(raw, raw.pos_enu_m)  # stay here (the vehicle's frame)
                sample = self.in_fleet_frame(raw)
                self.report(t, sample.pos_enu_m, sample.vel_enu_m_s)
                self.take_agreement()
                step = self.logic.step(t, sample.pos_enu_m, _charge_ah(link, self.drone), self.fleet_visited(),
                                       landed=True, all_waypoint_ids=self.all_ids)
                if step.rejoin:
                    # Back with a full battery: ask for a new epoch, so waypoints nobody could take (or that
                    # others released meanwhile) are bid again with this drone's fresh charge. Without rebidding
                    # the epoch still runs: the drone keeps its own tasks (a locked prefix) and only waypoints
                    # nobody holds are auctioned; skipping it left those unassigned until a timeout.
                    self.request_epoch()
                    self.bus.rejoin(start_position(self.scenario, self.drone), _charge_ah(link, self.drone))
                    log("rejoin", t, soc=round(_charge_ah(link, self.drone) / self.drone.battery_capacity_ah, 4))
                    return
                if self.logic.phase is Phase.FINISHED:
                    return


async def run_mission(link: VehicleLink, scenario: Scenario, drone: DroneSpec, options: RunOptions,
                            log: EventLog, zenoh_config: Any, mission_id: str, fleet: FleetOptions = FleetOptions(),
                            stop: asyncio.Event | None = None,
                            bus_options: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], Supervised]:
    """Fly the mission under `onboard.mission.supervisor.supervise` (stop, crash and takeover handling).
    ``bus_options``: extra keyword arguments of `open_bus` (injected faults, `skybid run --inject-faults`)."""
    mission = gossip_mission(scenario, mission_id)
    async with contextlib.AsyncExitStack() as stack:
        with link.holding_clock():  # opening zenoh is wall time: a lockstep world's clock waits for it
            bus = await stack.enter_async_context(open_bus(mission, drone.drone_id, zenoh_config,
                                                           **(bus_options or {})))
            # the vehicle's MAVLink for the bridge
            await stack.enter_async_context(open_tap(link, bus.session, mission_id, drone.drone_id))
        runner = MissionRunner(link, bus, scenario, drone, options, log, fleet)
        try:
            outcome = await supervise(runner.run(), link, runner, stop or asyncio.Event(), fleet.on_exit, log)
        finally:
            if runner.certs is not None:
                runner.certs.close()
        result = runner.summary()
        result["consensus"] = bus.stats.as_dict() | {"epochs": bus.core.epoch + 1}
        result["outcome"] = outcome.outcome.value
        return result, outcome
