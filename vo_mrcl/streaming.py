"""The streaming estimator: messages one at a time, in arrival order, with bounded memory.

:class:`StreamingEstimator` takes each robot's odometry and LED observations (or images,
through a detector) as they arrive and keeps a cooperative estimate of every robot up to date:

- Arrival order: messages are held for ``max_latency_s`` after the newest stamp seen and then
  released in stamp order, so a message that arrives late but within that latency (an LED
  observation behind newer odometry) goes where it belongs; older ones are dropped and counted
  (:attr:`StreamingEstimator.late`). A per-robot clock offset (robot clock - common clock) is
  removed from every stamp of that robot on arrival.
- Nodes: one pose per LED pixel time (the image stamp plus its row's time, as the batch), and a
  steady ``node_rate_hz`` fill where no LED was seen; each is made once the robot's odometry has
  passed it (its odometry pose is interpolated there).
- Estimation: the engine of :mod:`vo_mrcl.online` (iSAM2 on a fixed-lag window, chi-square
  gating against the odometry prediction, re-localization of lost robots, odometry calibration
  refitted on the recent window). A tree of robots joined by initial relative poses starts once
  its robots have seen LEDs at two places: its first poses then come from a robust alignment of
  what they saw so far. A robot may join late (its link then rests on its reference's current
  pose, with the reference's odometry drift since its start added to the link's uncertainty),
  fall silent and come back.
- Outputs: :meth:`StreamingEstimator.estimate` answers at any moment (the newest pose moved on
  by the newest odometry, with its covariance and status); :meth:`take_outputs` hands over the
  filtered estimate of each node as it is made and its smoothed one when it leaves the window,
  so a caller can write them as they are produced. Memory holds the window and the last
  ``ONLINE_CALIB_WINDOW_S`` of nodes, whatever the length of the run. Without a lag, the
  whole graph is re-solved at the end with the final calibration.
- Replay: :func:`run_online` feeds collected observations through it in stamp order.
"""

from __future__ import annotations

import heapq
import itertools
import time
from array import array
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

import gtsam
import numpy as np
from numpy.typing import NDArray

from vo_mrcl import factors, health
from vo_mrcl.batch import marginal_covariances, results_from
from vo_mrcl.estimates import Estimates
from vo_mrcl.forked import Forked
from vo_mrcl.geometry import (
    FloatArray,
    interpolate_se2,
    se2_adjoint,
    se2_between,
    se2_compose,
    se2_inverse,
    world_covariances,
)
from vo_mrcl.graph import (
    NODE_MASK,
    ROBOT_KEY_SHIFT,
    LedMeasurements,
    Problem,
    RobotNodes,
    correct_increments,
    footprint_residuals,
    led_measurements,
    nodes_in,
    seed_tree,
)
from vo_mrcl.noise_scale import estimated_noise
from vo_mrcl.observations import (
    LedCounts,
    LedTable,
    Observations,
    OdometryTrack,
    RobotObservations,
    led_count_warnings,
    screen_led,
)
from vo_mrcl.online import (
    CALIB_SIGMA_FITTED,
    CALIB_SIGMA_UNFITTED,
    ONLINE_CALIB_WINDOW_S,
    Engine,
    Gates,
    calibrated_sigmas,
    fit_calibration,
    join_order,
    onto_leds,
)
from vo_mrcl.records import Image, LedObservation, Odometry
from vo_mrcl.scenario import Camera, Scenario, odom_frames_in_root

# A calibration refit started at log time t applies at t + REFIT_APPLY_AFTER_S (it runs on the
# second core meanwhile); one that has not answered REFIT_TIMEOUT_S after that is skipped.
REFIT_APPLY_AFTER_S = 2.0
REFIT_TIMEOUT_S = 30.0
DEFAULT_MAX_LATENCY_S = 0.5  # messages later than this behind the newest stamp are dropped
SILENCE_S = 1.0  # no odometry for longer than this: no fill nodes in between
CLOCK_WARN_S = 0.1  # header stamps this far from their arrival (log_time) are warned about
MIN_WINDOW_NODES = 50  # a calibration window needs at least this many estimated nodes
Status = Literal["ok", "degraded", "unlocalized"]
Detector = Callable[[str, Image], list[LedObservation]]


@dataclass(frozen=True)
class PoseEstimate:
    """A robot's current estimate: T_world_robot (x_m, y_m, yaw_rad) at ``stamp_ns`` and its
    world covariance (3, 3) of (x, y, yaw), NaN where unknown; ``status`` with ``reason``."""

    robot: str
    stamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    covariance: FloatArray
    status: Status
    reason: str = ""


@dataclass(frozen=True, slots=True)
class NodeEstimate:
    """One node's estimate, T_world_robot (x, y, yaw): ``smoothed`` when it left the window
    (with every observation up to the lag after it, and the node's LED measurements with
    their gate decisions in ``leds.active``), else as filtered right after its update."""

    robot: str
    node: int
    stamp_ns: int
    pose: tuple[float, float, float]
    smoothed: bool
    leds: LedMeasurements | None = None


@dataclass(slots=True)
class _Node:
    index: int
    stamp_ns: int
    odom: FloatArray  # T_odom_base (3,) interpolated at the node
    leds: LedMeasurements
    pose: FloatArray | None = None  # latest estimate
    retired: bool = False


@dataclass
class _Robot:
    """One robot's stream state: its last odometry samples, LED observations waiting for the
    odometry to pass them, its recent nodes and its place in the tree."""

    shell: RobotNodes  # name, index, root, calibration, counters; leds = the node being gated
    camera: Camera
    ref: str | None
    T21: FloatArray | None
    sigma21: FloatArray | None
    odom_ns: list[int] = field(default_factory=list)  # samples since the last node (and one)
    odom: list[FloatArray] = field(default_factory=list)
    pending: list[tuple[int, int, LedObservation]] = field(default_factory=list)  # heap
    nodes: dict[int, _Node] = field(default_factory=dict)  # recent nodes by index
    waiting: list[_Node] = field(default_factory=list)  # made, not yet in the engine
    next_index: int = 0
    last_node_ns: int | None = None
    tip: _Node | None = None  # newest node in the engine
    drift_cov: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))
    newest_odom: tuple[int, FloatArray] | None = None  # newest received, for estimate()
    led_counts: LedCounts = field(default_factory=LedCounts)
    timing: RobotObservations | None = None  # the camera's pixel times (no data)
    places: set[tuple[float, float]] = field(default_factory=set)  # LED positions seen

    @property
    def name(self) -> str:
        return self.shell.name


class StreamingEstimator:
    """Cooperative localization of a scenario's robots from messages fed one at a time (see
    the module docstring). ``fixed_lag_s`` None takes the scenario's ``[online]
    fixed_lag_s``; 0 keeps the whole history (memory then grows with the run).
    ``refit_after_s``: log time from the start of a calibration refit to its use; 0 (a
    replay, which can wait for it) runs it here and uses it at once."""

    def __init__(self, scenario: Scenario, *, fixed_lag_s: float | None = None,
                 max_latency_s: float = DEFAULT_MAX_LATENCY_S,
                 detector: Detector | None = None,
                 refit_after_s: float = REFIT_APPLY_AFTER_S) -> None:
        self.scenario = scenario
        self.fixed_lag_s = scenario.online.fixed_lag_s if fixed_lag_s is None else fixed_lag_s
        self.max_latency_ns = round(max_latency_s * 1e9)
        # Each robot's clock minus the fleet's ([[robots]] clock_offset_s).
        self.clock_offsets_ns = {r.name: r.clock_offset_ns for r in scenario.robots}
        self.detector = detector
        self.step_ns = round(1e9 / scenario.graph.node_rate_hz)
        self.problem = _shell_problem(scenario)
        self.robots = {name: _robot_state(scenario, self.problem, name)
                       for name in scenario.names}
        self._by_key = {r.shell.index + 1: r for r in self.robots.values()}
        self.engine = Engine(self.fixed_lag_s)
        self.gates = Gates(self.problem)
        self.joined: set[str] = set()
        self.started: set[str] = set()
        self.live: set[str] = set()  # trees (root names) in the engine
        self.late: dict[str, int] = {}  # topic -> messages dropped as later than the latency
        self.duplicates = 0
        self.latencies_s = array("d")  # wall time of each engine update (8 bytes each)
        self.update_stamps_ns = array("q")
        self.calibration_refit_s: list[float] = []
        self._heap: list[tuple[int, int, int, object]] = []
        self._seq = itertools.count()
        self._newest_ns: int | None = None
        self._watermark_ns: int | None = None
        self._released_ns = 0  # stamp of the message being processed
        self._t_ref_ns: int | None = None
        self._outputs: list[NodeEstimate] = []
        self._fitted: set[str] = set()
        self._calib_info: dict[str, FloatArray] = {}
        # The running calibration refit: (log time to apply it, its job), and the refits
        # skipped because their child did not answer.
        self._refit: tuple[int, Forked[tuple[list[tuple[str, FloatArray, FloatArray,
                                                      FloatArray]], float]]] | None = None
        self.refits_skipped = 0
        self._refit_after_ns = round(refit_after_s * 1e9)
        self.refit_in_child = refit_after_s > 0  # False: each refit runs here when it applies
        period = scenario.online.calibration_period_s
        self._calib_period_ns = round(period * 1e9) if period > 0 else 0
        self._estimate_noise = scenario.online.estimate_odometry_noise
        self._next_calib_ns: int | None = None
        self._next_try_ns: dict[str, int] = {}  # tree -> when to try to start it again
        self._link_factors: list[gtsam.NonlinearFactor] = []  # full history only
        # Full history, after finish(): the re-solved graph, its values and robots.
        self._final: tuple[gtsam.NonlinearFactorGraph, gtsam.Values,
                           list[RobotNodes]] | None = None

    # --- input ------------------------------------------------------------------------------

    def add(self, record: object) -> None:
        """Feed any record; kinds the estimator does not use are ignored."""
        if isinstance(record, Odometry):
            self.add_odometry(record)
        elif isinstance(record, LedObservation):
            self.add_led(record)
        elif isinstance(record, Image):
            self.add_image(record)

    def add_odometry(self, odom: Odometry) -> None:
        r = self.robots.get(odom.robot)
        if r is None:
            return
        stamp = odom.stamp_ns - self.clock_offsets_ns.get(odom.robot, 0)
        if self._arrive(stamp, 1, odom, f"/{odom.robot}/odom") and (
                r.newest_odom is None or stamp > r.newest_odom[0]):
            r.newest_odom = (stamp, np.array([odom.x_m, odom.y_m, odom.yaw_rad]))

    def add_led(self, obs: LedObservation) -> None:
        if obs.robot not in self.robots:
            return
        stamp = obs.stamp_ns - self.clock_offsets_ns.get(obs.robot, 0)
        self._arrive(stamp, 0, obs, f"/{obs.robot}/led")

    def add_image(self, image: Image) -> None:
        """Run the detector on ``image`` (a ``ValueError`` without one) and feed its LEDs."""
        if image.robot not in self.robots:
            return
        if self.detector is None:
            raise ValueError(f"/{image.robot}/camera/image_raw: StreamingEstimator was made "
                             "without a detector; pass detector= or feed /led observations")
        for obs in self.detector(image.robot, image):
            self.add_led(obs)

    def finish(self) -> None:
        """End of the stream: release every held message, make the last nodes and hand over
        the smoothed estimate of every pose still in the window."""
        self._release(None)
        if self._refit is not None:
            self._refit[1].close()
            self._refit = None
        estimate = self.engine.estimate() if self.live else None
        if estimate is not None and self.engine.lag is None:
            estimate = self._resolved(estimate)
        for r in self.robots.values():
            for node in r.nodes.values():
                key = r.shell.key(node.index)
                if node.retired or estimate is None or not estimate.exists(key):
                    continue
                p = estimate.atPose2(key)
                self._retire(r, node, np.array([p.x(), p.y(), p.theta()]))

    def _resolved(self, estimate: gtsam.Values) -> gtsam.Values:
        """Full history, at the end: the whole graph re-solved from the engine's ``estimate``
        with every odometry edge corrected by the final calibration (edges made before the
        calibration converged would otherwise twist the yaw), the gates' decisions and the
        links; a few warm-started iterations let relinearization settle. The graph is kept for
        :meth:`smoothed_covariances`."""
        robots = []
        for r in self.robots.values():
            nodes = [n for n in r.nodes.values() if estimate.exists(r.shell.key(n.index))]
            if [n.index for n in nodes] != list(range(len(nodes))):
                return estimate  # not the whole history of this robot: nothing to re-solve
            if nodes:
                robots.append(_as_robot_nodes(r, nodes))
        problem = Problem({r.name: r for r in robots}, self.problem.noise,
                          self.problem.settings, self.problem.cameras, {}, [])
        graph = problem.graph()
        for f in self._link_factors:
            graph.add(f)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(problem.settings.lm_max_iterations)
        params.setRelativeErrorTol(1e-7)
        values = gtsam.LevenbergMarquardtOptimizer(graph, estimate, params).optimize()
        self._final = (graph, values, robots)
        return values

    def smoothed_covariances(self) -> dict[str, FloatArray]:
        """Full history, after :meth:`finish`: each robot's marginal covariances (N, 3, 3) of
        (x, y, yaw) in world at its smoothed poses; empty with a lag (or a singular graph)."""
        if self._final is None:
            return {}
        graph, values, robots = self._final
        try:
            body = marginal_covariances(graph, values, robots)
        except RuntimeError:
            return {}
        return {r.name: world_covariances(nodes_in(values, r)[1], body[r.name]) for r in robots}

    def _arrive(self, stamp_ns: int, rank: int, record: object, topic: str) -> bool:
        """Hold a message until the latency has passed; count it (and say False) if it is
        already too late."""
        if self._watermark_ns is not None and stamp_ns < self._watermark_ns:
            self._count_late(topic)
            return False
        if self._t_ref_ns is None:
            self._t_ref_ns = stamp_ns
        heapq.heappush(self._heap, (stamp_ns, rank, next(self._seq), record))
        if self._newest_ns is None or stamp_ns > self._newest_ns:
            self._newest_ns = stamp_ns
        self._release(self._newest_ns - self.max_latency_ns)
        return True

    def _count_late(self, topic: str, n: int = 1) -> None:
        self.late[topic] = self.late.get(topic, 0) + n

    def _release(self, upto_ns: int | None) -> None:
        """Process the held messages up to ``upto_ns`` (all of them: None) in stamp order."""
        if upto_ns is not None:
            self._watermark_ns = max(self._watermark_ns or upto_ns, upto_ns)
        while self._heap and (upto_ns is None or self._heap[0][0] <= upto_ns):
            stamp, _, _, record = heapq.heappop(self._heap)
            self._released_ns = stamp
            if isinstance(record, Odometry):
                self._on_odometry(self.robots[record.robot], stamp, record)
            else:
                assert isinstance(record, LedObservation)
                self._on_led(self.robots[record.robot], stamp, record)

    # --- nodes ------------------------------------------------------------------------------

    def _on_odometry(self, r: _Robot, stamp_ns: int, odom: Odometry) -> None:
        if r.odom_ns and stamp_ns <= r.odom_ns[-1]:
            self.duplicates += 1
            return
        pose = np.array([odom.x_m, odom.y_m, odom.yaw_rad])
        if not np.all(np.isfinite(pose)):
            return
        r.odom_ns.append(stamp_ns)
        r.odom.append(pose)
        if r.last_node_ns is None:
            self._new_node(r, stamp_ns, [])
        self._make_nodes(r)

    def _on_led(self, r: _Robot, stamp_ns: int, obs: LedObservation) -> None:
        if stamp_ns != obs.stamp_ns:
            obs = _restamped(obs, stamp_ns)
        clean = screen_led(obs, self.scenario, r.led_counts)
        if clean is None:
            return
        pixel_ns = _pixel_stamp_ns(r, clean)
        if r.last_node_ns is not None and pixel_ns <= r.last_node_ns:
            self._count_late(f"/{r.name}/led")
            return
        heapq.heappush(r.pending, (pixel_ns, next(self._seq), clean))
        self._make_nodes(r)

    def _make_nodes(self, r: _Robot) -> None:
        """Nodes of ``r`` up to its newest odometry: its waiting LED times, and fill nodes
        where the gap to the next node is certain to exceed 1.5 node steps."""
        if not r.odom_ns or r.last_node_ns is None:
            return
        t, step = r.odom_ns[-1], self.step_ns
        while True:
            fill_before = r.last_node_ns + step + step // 2
            nxt = r.pending[0][0] if r.pending else None
            if nxt is not None and nxt <= t and nxt < fill_before:
                group = []
                while r.pending and r.pending[0][0] == nxt:
                    group.append(heapq.heappop(r.pending)[2])
                if nxt <= r.last_node_ns:  # before the robot's first odometry
                    self._count_late(f"/{r.name}/led", len(group))
                    continue
                self._new_node(r, nxt, group)
            elif t >= fill_before and (nxt is None or nxt >= fill_before):
                self._new_node(r, self._fill_time(r, r.last_node_ns + step), [])
            else:
                break
        keep = max(0, int(np.searchsorted(r.odom_ns, r.last_node_ns, side="right")) - 1)
        del r.odom_ns[:keep], r.odom[:keep]

    @staticmethod
    def _fill_time(r: _Robot, stamp_ns: int) -> int:
        """``stamp_ns``, or the end of the odometry silence (longer than ``SILENCE_S``) it
        falls in: nothing was heard from the robot there, so no pose is made up for it."""
        k = int(np.searchsorted(r.odom_ns, stamp_ns))
        if 0 < k < len(r.odom_ns) and r.odom_ns[k] - r.odom_ns[k - 1] > SILENCE_S * 1e9:
            return r.odom_ns[k]
        return stamp_ns

    def _new_node(self, r: _Robot, stamp_ns: int, leds: list[LedObservation]) -> None:
        odom = r.odom[0] if len(r.odom) == 1 else interpolate_se2(
            np.asarray(r.odom_ns, np.int64), np.asarray(r.odom), np.array([stamp_ns]))[0]
        node = _Node(r.next_index, stamp_ns, odom,
                     _node_measurements(self.scenario, r, stamp_ns, r.next_index, leds))
        r.next_index += 1
        r.last_node_ns = stamp_ns
        r.nodes[node.index] = node
        r.waiting.append(node)
        if len(node.leds) and len(r.places) < 2:
            r.places.update(tuple(xy) for xy in np.round(node.leds.led_world[:, :2], 3).tolist())
        if node.index == 0:
            self.started.add(r.name)
            self._join_started()
        self._advance(r)
        self._maybe_refit(stamp_ns)

    # --- into the engine --------------------------------------------------------------------

    def _advance(self, r: _Robot) -> None:
        """Put ``r``'s waiting nodes into the engine if its tree is live, or start the tree
        once it can be."""
        if r.name not in self.joined:
            return
        if r.shell.root in self.live:
            self._update([(r, n) for n in self._take_waiting(r)], now_ns=r.last_node_ns)
        else:
            self._try_start(r.shell.root)

    def _take_waiting(self, r: _Robot) -> list[_Node]:
        nodes, r.waiting = r.waiting, []
        return nodes

    def _join_started(self) -> None:
        """Join the robots that now can (see :func:`vo_mrcl.online.join_order`): a robot joining a
        live tree brings its link factor and its waiting nodes in one update."""
        ref_of = {name: r.ref for name, r in self.robots.items() if r.ref is not None}
        for name in join_order(self.started, self.joined, ref_of):
            r = self.robots[name]
            if r.shell.root not in self.live:
                continue
            graph = gtsam.NonlinearFactorGraph()
            first = self._link(r, graph)
            self._update([(r, n) for n in self._take_waiting(r)], graph=graph, first=first,
                         now_ns=r.last_node_ns)

    def _link(self, r: _Robot, graph: gtsam.NonlinearFactorGraph) -> FloatArray:
        """Add ``r``'s initial relative pose to ``graph`` as a factor from its reference's
        first pose (still in the window) or its newest; returns ``r``'s first pose."""
        assert r.ref is not None and r.T21 is not None and r.sigma21 is not None
        a = self.robots[r.ref]
        assert a.tip is not None and a.tip.pose is not None
        first_key = a.shell.key(0)
        early = 0 in a.nodes and (self.engine.lag is None or first_key in self.engine.window)
        ref_node = a.nodes[0] if early else a.tip
        drift = np.zeros((3, 3)) if early else a.drift_cov
        b_odom = r.waiting[0].odom
        Z, cov = link_measurement(ref_node.odom, b_odom, r.T21, r.sigma21, drift)
        graph.add(self._link_factor(a.shell.key(ref_node.index), r.shell.key(0), Z, cov))
        if not early:  # a late joiner is gated by the link's and its reference's uncertainty
            A = se2_adjoint(se2_inverse(Z))
            P_a = self.gates.cov.get(a.name, np.zeros((3, 3)))
            self.gates.cov[r.name] = cov + A @ P_a @ A.T
        assert ref_node.pose is not None
        return se2_compose(ref_node.pose, Z)

    def _try_start(self, root: str) -> None:
        """Start a tree once its joined robots have seen LEDs at two places: the first poses
        come from aligning what they saw so far to the map (:func:`vo_mrcl.graph.seed_tree`),
        and the LEDs whose footprints land within ``gate_distance_m`` of their LED there
        must still cover two places. Tried again after a tenth of the time waited so far
        (at least a second): the alignment looks at every waiting node."""
        members = [r for r in self.robots.values() if r.shell.root == root
                   and r.name in self.joined]
        now_ns = max(r.last_node_ns or 0 for r in members)
        if len(set().union(*(r.places for r in members))) < 2 or \
                now_ns < self._next_try_ns.get(root, now_ns):
            return
        first_ns = min(r.waiting[0].stamp_ns for r in members if r.waiting)
        self._next_try_ns[root] = now_ns + max(1_000_000_000, (now_ns - first_ns) // 10)
        waiting = {r.name: _as_robot_nodes(r, r.waiting) for r in members if r.waiting}
        seeds = seed_tree(list(waiting.values()))
        if not seeds or len(self._fitting_places(waiting, seeds)) < 2:
            return
        for r in members:
            r.shell.rejected = 0  # the engine's gate decides from here on
        graph = gtsam.NonlinearFactorGraph()
        for r in members:
            if r.ref is not None:
                assert r.T21 is not None and r.sigma21 is not None  # set with ref
                a = self.robots[r.ref]
                Z, cov = link_measurement(a.nodes[0].odom, r.nodes[0].odom, r.T21, r.sigma21,
                                          np.zeros((3, 3)))
                graph.add(self._link_factor(a.shell.key(0), r.shell.key(0), Z, cov))
        items = sorted(((r, n) for r in members for n in self._take_waiting(r)),
                       key=lambda rn: (rn[1].stamp_ns, rn[0].shell.index))
        firsts = {r.name: seeds[r.name][0] for r in members if r.name in seeds}
        self.live.add(root)
        self._update(items, graph=graph, firsts=firsts, now_ns=items[-1][1].stamp_ns)

    def _link_factor(self, key_a: int, key_b: int, Z: FloatArray, cov: FloatArray
                     ) -> gtsam.NonlinearFactor:
        """The between factor of a link (kept for the full-history re-solve at the end)."""
        f = gtsam.BetweenFactorPose2(key_a, key_b, gtsam.Pose2(*Z),
                                     gtsam.noiseModel.Gaussian.Covariance(cov))
        if self.engine.lag is None:
            self._link_factors.append(f)
        return f

    def _fitting_places(self, waiting: Mapping[str, RobotNodes],
                        seeds: Mapping[str, FloatArray]) -> set[tuple[float, float]]:
        """LED positions whose footprints land within ``gate_distance_m`` of them at the
        seeds; each robot's others are counted as rejected (so far)."""
        places: set[tuple[float, float]] = set()
        for name, rn in waiting.items():
            if name not in seeds or not len(rn.leds):
                continue
            ok = footprint_residuals(rn, seeds[name]) <= self.problem.settings.gate_distance_m
            self.robots[name].shell.rejected = int(np.sum(~ok))
            places.update(tuple(xy) for xy in np.round(rn.leds.led_world[ok, :2], 3).tolist())
        return places

    def _update(self, items: list[tuple[_Robot, _Node]], *,
                graph: gtsam.NonlinearFactorGraph | None = None,
                first: FloatArray | None = None, firsts: Mapping[str, FloatArray] | None = None,
                now_ns: int | None = None) -> None:
        """Gate, build and add the factors of ``items`` (nodes in time order) in one engine
        update; ``first``/``firsts`` give a robot's first pose where it has none before."""
        if not items and (graph is None or graph.size() == 0):
            return
        graph = graph if graph is not None else gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        assert self._t_ref_ns is not None and now_ns is not None
        now_s = (now_ns - self._t_ref_ns) * 1e-9
        for r, node in items:
            start = first if first is not None else (firsts or {}).get(r.name)
            pred = self._step(r, node, graph, start)
            key = r.shell.key(node.index)
            values.insert(key, gtsam.Pose2(*pred))
            stamps[key] = now_s
            node.pose = pred
            r.tip = node
        sighted = [r.shell.key(node.index) for r, node in items if node.leds.active.any()]
        t0 = time.perf_counter()
        self.engine.update(graph, values, stamps, sighted)
        for r, node in items:
            node.pose = self.engine.pose(r.shell.key(node.index))
        self.latencies_s.append(time.perf_counter() - t0)
        self.update_stamps_ns.append(self._released_ns)  # the log time of the update
        for r, node in items:
            assert node.pose is not None  # read from the engine above
            self._outputs.append(NodeEstimate(r.name, node.index, node.stamp_ns,
                                              _triple(node.pose), False))
        self._collect_retired()

    def _step(self, r: _Robot, node: _Node, graph: gtsam.NonlinearFactorGraph,
              start: FloatArray | None) -> FloatArray:
        """Odometry edge from ``r``'s newest pose, gating of ``node``'s LEDs against the
        prediction, LED factors."""
        prev = r.tip
        if prev is not None and prev.pose is not None:
            raw = se2_between(prev.odom, node.odom)
            z = correct_increments(raw[None], r.shell.calibration)[0]
            sig = factors.odometry_sigmas(np.hypot(raw[None, 0], raw[None, 1]), raw[None, 2],
                                          self.problem.noise, r.shell.odometry_variance_scale)[0]
            s = calibrated_sigmas(raw, sig, CALIB_SIGMA_FITTED if r.name in self._fitted
                                   else CALIB_SIGMA_UNFITTED)
            self.gates.propagate(r.shell, z, s)
            A = se2_adjoint(se2_inverse(z))
            r.drift_cov = A @ r.drift_cov @ A.T + np.diag(s ** 2)
            pred = se2_compose(prev.pose, z)
            graph.add(gtsam.BetweenFactorPose2(r.shell.key(prev.index), r.shell.key(node.index),
                                               gtsam.Pose2(*z),
                                               gtsam.noiseModel.Diagonal.Sigmas(s)))
        else:
            assert start is not None, f"{r.name}: node {node.index} has no predecessor"
            pred = np.asarray(start, float).copy()
        return self._gate(r, node, pred, graph)

    def _gate(self, r: _Robot, node: _Node, pred: FloatArray,
              graph: gtsam.NonlinearFactorGraph) -> FloatArray:
        """Test ``node``'s LEDs at ``pred``; add the accepted ones; the re-localized pose."""
        if not len(node.leds):
            return pred
        r.shell.leds = node.leds
        ok, back = self.gates.test(r.shell, list(range(len(node.leds))), pred, node.stamp_ns)
        if back:
            moved = onto_leds(r.shell, np.asarray(ok, np.int64), pred)
            self.gates.logs[r.name].relocalize(node.stamp_ns, float(np.hypot(*(moved - pred)[:2])),
                                               node.leds.led_world[ok[0], :2])
            pred = moved
        for f in self.problem.led_factors(r.shell, np.asarray(ok, np.int64)):
            graph.add(f)
        return pred

    # --- outputs ----------------------------------------------------------------------------

    def _collect_retired(self) -> None:
        for key, pose in self.engine.retired:
            r = self._by_key[key >> ROBOT_KEY_SHIFT]
            node = r.nodes.get(key & NODE_MASK)
            if node is not None:
                self._retire(r, node, pose)
        self.engine.retired.clear()
        self._trim()

    def _retire(self, r: _Robot, node: _Node, pose: FloatArray) -> None:
        node.pose = pose
        node.retired = True
        self._outputs.append(NodeEstimate(r.name, node.index, node.stamp_ns, _triple(pose),
                                          True, node.leds))

    def _trim(self) -> None:
        """Forget retired nodes older than the calibration window (bounded memory)."""
        keep_ns = round(ONLINE_CALIB_WINDOW_S * 1e9)
        for r in self.robots.values():
            if r.last_node_ns is None:
                continue
            while r.nodes:
                index, node = next(iter(r.nodes.items()))
                if not node.retired or node.stamp_ns >= r.last_node_ns - keep_ns \
                        or node is r.tip:
                    break
                del r.nodes[index]

    def take_outputs(self) -> list[NodeEstimate]:
        """The node estimates made since the last call (filtered and smoothed), in order."""
        out, self._outputs = self._outputs, []
        return out

    def estimate(self, robot: str) -> PoseEstimate:
        """``robot``'s estimate now: its newest pose moved on by the odometry received since,
        the gate's covariance of it in world, and the status (``degraded`` while lost)."""
        r = self.robots[robot]
        tip = r.tip
        nan = np.full((3, 3), np.nan)
        if tip is None or tip.pose is None:
            why = ("no odometry yet" if r.last_node_ns is None else
                   "waiting for LEDs at two places (or for its reference robot)")
            return PoseEstimate(robot, r.last_node_ns or 0, np.nan, np.nan, np.nan, nan,
                                "unlocalized", why)
        pose, stamp = tip.pose, tip.stamp_ns
        if r.newest_odom is not None and r.newest_odom[0] > stamp:
            stamp = r.newest_odom[0]
            pose = se2_compose(pose, se2_between(tip.odom, r.newest_odom[1]))
        cov_body = self.gates.cov.get(robot)
        cov = nan if cov_body is None else _world(pose, cov_body)
        log = self.gates.logs[robot]
        if log.lost:
            return PoseEstimate(robot, stamp, *_triple(pose), cov, "degraded",
                                "its LED observations keep failing the gate: lost")
        if log.awaiting_confirmation:
            return PoseEstimate(robot, stamp, *_triple(pose), cov, "degraded",
                                "re-localized, not yet confirmed by an LED elsewhere")
        return PoseEstimate(robot, stamp, *_triple(pose), cov, "ok")

    def warnings(self, source: str) -> list[str]:
        """What the user should know about the stream so far: late, duplicated and
        unusable messages, by topic."""
        out = []
        for topic, n in sorted(self.late.items()):
            out.append(f"{source}: {topic}: {n} messages came more than "
                       f"{self.max_latency_ns * 1e-9:g} s after newer ones (or before the "
                       "robot's first odometry) and were dropped; raise the latency if they "
                       "are only slow")
        if self.duplicates:
            out.append(f"{source}: {self.duplicates} odometry messages repeated or went back "
                       "in time on their robot's clock; they were dropped")
        for name, r in self.robots.items():
            out += led_count_warnings(source, name, r.led_counts)
        return out

    def unlocalized_reason(self, robot: str) -> str:
        """Why ``robot`` has no estimate (yet), naming the robots of its tree."""
        r = self.robots[robot]
        members = sorted(n for n, x in self.robots.items() if x.shell.root == r.shell.root)
        places = set().union(*(self.robots[m].places for m in members))
        if r.next_index == 0:
            why = "no odometry message"
        elif not places:
            why = "no LED observation"
        elif len(places) < 2:
            why = "only one LED position seen (yaw about it is unobservable)"
        elif robot not in self.joined:
            why = f"its reference robot {r.ref} never started (no LED fix through the link)"
        else:
            why = "the LED footprints did not fix the odometry frame"
        return f"{why} in robots {', '.join(members)}"

    def window_poses(self) -> int:
        """Poses in the engine's window now (all of them without a lag)."""
        if self.engine.lag is not None:
            return len(self.engine.window)
        return sum(r.next_index for r in self.robots.values())

    def info(self) -> dict[str, object]:
        """Counters and timings of the run so far, for ``Estimates.info``."""
        lat = np.frombuffer(self.latencies_s, np.float64) if self.latencies_s else np.zeros(0)
        out: dict[str, object] = {
            "updates": len(lat), "fixed_lag_s": float(self.fixed_lag_s or 0.0),
            "max_latency_s": self.max_latency_ns * 1e-9,
            "window_poses_max": self.engine.window_max,
            "late_dropped": dict(self.late), "duplicates": self.duplicates,
            "calibration_refits": len(self.calibration_refit_s),
            "calibration_refit_s": float(np.sum(self.calibration_refit_s)),
            "calibration_refits_skipped": self.refits_skipped,
            "calibration": {n: [float(v) for v in r.shell.calibration]
                            for n, r in self.robots.items()},
            "odometry_noise": {n: estimated_noise(self.problem.noise,
                                                  r.shell.odometry_variance_scale)
                               for n, r in self.robots.items()},
            "rejected": {n: r.shell.rejected for n, r in self.robots.items()},
            "gate": self.gates.counts.as_dict(),
            "resets": {n: log.losses for n, log in self.gates.logs.items() if log.losses}}
        if len(lat):
            out.update({"latency_p50_s": float(np.median(lat)),
                        "latency_p99_s": float(np.percentile(lat, 99))})
            out.update(_first_and_last_minute(lat, np.frombuffer(self.update_stamps_ns,
                                                                 np.int64)))
        return out

    # --- odometry calibration ---------------------------------------------------------------

    def _maybe_refit(self, stamp_ns: int) -> None:
        """Every ``[online] calibration_period_s``, refit each live tree's odometry
        calibration (and noise) on its last ``ONLINE_CALIB_WINDOW_S`` of estimates. The fit
        runs in a child process on the second core while the estimator goes on, and applies
        ``refit_after_s`` of log time after it started (the same place in every run of the
        same log and delay: a replay with the delay gives what live gave)."""
        if not self._calib_period_ns:
            return
        if self._refit is not None and stamp_ns >= self._refit[0]:
            self._apply_refit()
        if self._next_calib_ns is None:
            self._next_calib_ns = stamp_ns + self._calib_period_ns
        if stamp_ns < self._next_calib_ns or not self.live or self._refit is not None:
            return
        self._next_calib_ns = stamp_ns + self._calib_period_ns
        trees = [[w for r in self.robots.values() if r.shell.root == root
                  for w in [self._calibration_window(r, stamp_ns)] if w is not None]
                 for root in sorted(self.live)]
        job = Forked(_refit_trees, self.problem, trees, dict(self._calib_info),
                     self._estimate_noise, in_child=self.refit_in_child)
        self._refit = (stamp_ns + self._refit_after_ns, job)
        if not self._refit_after_ns:
            self._apply_refit()

    def _apply_refit(self) -> None:
        """The pending refit's calibrations, noise scales and information, into the robots. A
        refit that failed, whose child died or did not answer within ``REFIT_TIMEOUT_S`` is
        skipped and counted (``calibration_refits_skipped``)."""
        assert self._refit is not None
        job, self._refit = self._refit[1], None
        try:
            results, seconds = job.result(timeout_s=REFIT_TIMEOUT_S, rerun=False)
        except Exception:  # the calibration is a refinement: a failed refit keeps it
            self.refits_skipped += 1
            return
        for name, calibration, scale, info in results:
            shell = self.robots[name].shell
            shell.calibration, shell.odometry_variance_scale = calibration, scale
            self._calib_info[name] = info
            self._fitted.add(name)
        self.calibration_refit_s.append(seconds)

    def _calibration_window(self, r: _Robot, stamp_ns: int
                            ) -> tuple[RobotNodes, RobotNodes, FloatArray] | None:
        lo = stamp_ns - round(ONLINE_CALIB_WINDOW_S * 1e9)
        nodes = [n for n in r.nodes.values()
                 if lo <= n.stamp_ns <= stamp_ns and n.pose is not None]
        if len(nodes) < MIN_WINDOW_NODES:
            return None
        # Consecutive nodes only: the window's odometry edges join neighbours.
        start = len(nodes) - 1
        while start > 0 and nodes[start - 1].index == nodes[start].index - 1:
            start -= 1
        nodes = nodes[start:]
        if len(nodes) < MIN_WINDOW_NODES:
            return None
        window = _as_robot_nodes(r, nodes)
        return r.shell, window, np.array([n.pose for n in nodes])


# --- helpers --------------------------------------------------------------------------------


def _refit_trees(problem: Problem, trees: list[list[tuple[RobotNodes, RobotNodes, FloatArray]]],
                 info: dict[str, FloatArray], noise: bool
                 ) -> tuple[list[tuple[str, FloatArray, FloatArray, FloatArray]], float]:
    """:func:`~vo_mrcl.online.fit_calibration` of each tree's windows (in the refit's child):
    per robot refitted, its new calibration, odometry variance scales and calibration
    information; and the seconds it took."""
    t0 = time.perf_counter()
    out = []
    for wins in trees:
        fitted = set(fit_calibration(problem, wins, info, noise))
        out += [(r.name, r.calibration.copy(), r.odometry_variance_scale.copy(), info[r.name])
                for r, _, _ in wins if r.name in fitted]
    return out, time.perf_counter() - t0


def link_measurement(odom_a: FloatArray, odom_b: FloatArray, T21: FloatArray, sigma21: FloatArray,
                     drift_a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The between measurement (3,) from robot a's pose with odometry ``odom_a`` to robot b's
    with ``odom_b``, given b's odom frame ``T21`` in a's (1-sigma ``sigma21`` of x, y, yaw), and
    its covariance (3, 3) in the tangent of the measurement: the link's, plus ``drift_a`` (a's
    odometry drift since its start, in its body frame at ``odom_a``) carried across."""
    def between(T: FloatArray) -> FloatArray:
        return se2_compose(se2_compose(se2_inverse(odom_a), T), odom_b)

    Z = between(np.asarray(T21, float))
    Zi = gtsam.Pose2(*Z).inverse()
    J = np.zeros((3, 3))
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        J[:, k] = gtsam.Pose2.Logmap(Zi.compose(gtsam.Pose2(*between(T21 + d)))) / eps
    A = se2_adjoint(se2_inverse(Z))
    cov = J @ np.diag(np.square(sigma21)) @ J.T + A @ drift_a @ A.T
    return Z, 0.5 * (cov + cov.T)


def _shell_problem(scenario: Scenario) -> Problem:
    """The estimator's :class:`Problem`: settings, cameras, map and links, with one empty
    robot per scenario robot (the node being gated is put into its ``leds``)."""
    roots = odom_frames_in_root(scenario)
    robots = {}
    for index, robot in enumerate(scenario.robots):
        root, T_root_odom, _ = roots[robot.name]
        robots[robot.name] = RobotNodes(robot.name, index, np.zeros(0, np.int64),
                                        np.zeros((0, 3)), _empty_measurements(), root,
                                        T_root_odom)
    links = [(r.initial_relative_pose.reference, r.name, r.initial_relative_pose.T_ref_odom,
              np.asarray(r.initial_relative_pose.sigma, float))
             for r in scenario.robots if r.initial_relative_pose is not None]
    map_xy = np.array([led.position_world_m[:2] for led in scenario.leds.values()], float)
    cameras = {r.name: r.camera for r in scenario.robots}
    return Problem(robots, scenario.noise, scenario.graph, cameras, {}, links, map_xy=map_xy)


def _robot_state(scenario: Scenario, problem: Problem, name: str) -> _Robot:
    robot = scenario.robot(name)
    link = robot.initial_relative_pose
    timing = RobotObservations(name, robot.camera, OdometryTrack(
        name, np.zeros(1, np.int64), np.zeros((1, 3))), [], np.zeros(0, np.int64))
    return _Robot(problem.robots[name], robot.camera, link.reference if link else None,
                  np.asarray(link.T_ref_odom, float) if link else None,
                  np.asarray(link.sigma, float) if link else None, timing=timing)


def _empty_measurements() -> LedMeasurements:
    return LedMeasurements(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64),
                           np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2)),
                           np.zeros(0, np.int64))


def _node_measurements(scenario: Scenario, r: _Robot, stamp_ns: int, index: int,
                       leds: list[LedObservation]) -> LedMeasurements:
    """The LED measurements of one node (index ``index``) as the batch builds them."""
    if not leds:
        return _empty_measurements()
    ro = RobotObservations(r.name, r.camera, OdometryTrack(r.name, np.array([stamp_ns]),
                                                           np.zeros((1, 3))),
                           LedTable.from_observations(r.name, leds), np.zeros(0, np.int64))
    m = led_measurements(ro, np.array([stamp_ns], np.int64), scenario, scenario.noise)
    m.node = np.full(len(m), index, np.int64)
    return m


def _as_robot_nodes(r: _Robot, nodes: list[_Node]) -> RobotNodes:
    """Consecutive ``nodes`` of ``r`` as a robot of their own (node indices from 0; the LED
    rows the gates rejected stay inactive)."""
    first = nodes[0].index
    parts = [n.leds for n in nodes if len(n.leds)]
    if parts:
        cat = {f: np.concatenate([getattr(m, f) for m in parts])
               for f in ("node", "led_world", "kind", "value", "cov", "footprint_base",
                         "led_id", "active")}
        cat["node"] = cat["node"] - first
        leds = LedMeasurements(**cat)
    else:
        leds = _empty_measurements()
    s = r.shell
    return RobotNodes(s.name, s.index, np.array([n.stamp_ns for n in nodes], np.int64),
                      np.array([n.odom for n in nodes]), leds, s.root, s.T_root_odom,
                      s.calibration.copy(), s.odometry_variance_scale.copy())


def _pixel_stamp_ns(r: _Robot, obs: LedObservation) -> int:
    """When the LED centre was exposed (contract rule 5), as the batch's node times."""
    assert r.timing is not None
    return r.timing.pixel_stamp_ns(obs)


def _restamped(obs: LedObservation, stamp_ns: int) -> LedObservation:
    return replace(obs, stamp_ns=stamp_ns)


def _first_and_last_minute(lat: FloatArray, stamps_ns: NDArray[np.int64]) -> dict[str, float]:
    """Update latency p50/p99 (s) in the first and the last minute of the run: flat means
    the cost of an update does not grow with the run."""
    out = {}
    minute = 60_000_000_000
    for name, sel in (("first", stamps_ns < stamps_ns[0] + minute),
                      ("last", stamps_ns > stamps_ns[-1] - minute)):
        out[f"latency_{name}_minute_p50_s"] = float(np.median(lat[sel]))
        out[f"latency_{name}_minute_p99_s"] = float(np.percentile(lat[sel], 99))
    return out


def _triple(p: FloatArray) -> tuple[float, float, float]:
    return float(p[0]), float(p[1]), float(p[2])


def _world(pose: FloatArray, cov_body: FloatArray) -> FloatArray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R @ cov_body @ R.T


def feed(estimator: StreamingEstimator, records: Iterable[object]) -> None:
    """Feed ``records`` one at a time, in their order."""
    for record in records:
        estimator.add(record)


def replay_records(observations: Observations) -> Iterator[Odometry | LedObservation]:
    """The odometry and LED observations of ``observations`` as records in stamp order (LEDs
    first at equal stamps), as a robot would have published them: on its own clock (the
    observations are on the fleet's, ``[[robots]] clock_offset_s`` is added back)."""
    def of(name: str) -> Iterator[tuple[int, int, Odometry | LedObservation]]:
        ro = observations.robots[name]
        off = observations.scenario.robot(name).clock_offset_ns
        odo = ((int(t), 1, Odometry(name, int(t) + off, float(x), float(y), float(yaw)))
               for t, (x, y, yaw) in zip(ro.odometry.stamps_ns, ro.odometry.poses.tolist(),
                                         strict=True))
        leds = ((obs.stamp_ns, 0, _restamped(obs, obs.stamp_ns + off) if off else obs)
                for obs in ro.leds)
        return heapq.merge(leds, odo, key=lambda item: (item[0], item[1]))

    streams = [of(name) for name in observations.robots]
    for _, _, record in heapq.merge(*streams, key=lambda item: (item[0], item[1])):
        yield record


# --- the run's record, for the output folder ------------------------------------------------


@dataclass(frozen=True, slots=True)
class NodePoses:
    """A node that left the window: its smoothed pose and the filtered one made for it (the
    smoothed one where none was), each T_world_robot (x, y, yaw)."""

    robot: str
    stamp_ns: int
    smoothed: tuple[float, float, float]
    filtered: tuple[float, float, float]


class _RobotTrack:
    """One robot's node estimates and LED decisions, in flat typed arrays (about 56 bytes a
    node and 50 an LED measurement); the filtered poses of the nodes still in the window by
    node."""

    def __init__(self) -> None:
        self.smoothed_ns = array("q")
        self.smoothed = array("d")
        self.filtered = array("d")  # at the smoothed nodes
        self.made: dict[int, tuple[float, float, float]] = {}  # filtered, not yet smoothed
        self.led_node = array("q")  # index into the smoothed nodes
        self.led_world = array("d")
        self.led_foot = array("d")
        self.led_active = array("b")


class OnlineRecorder:
    """Collects :meth:`StreamingEstimator.take_outputs` as they come and makes the run's
    ``online`` (smoothed) and ``online-filtered`` :class:`~vo_mrcl.estimates.Estimates` at the
    end (the poses only, not the window: what the output folder needs)."""

    def __init__(self, estimator: StreamingEstimator) -> None:
        self.estimator = estimator
        self.tracks = {name: _RobotTrack() for name in estimator.robots}

    def take(self, outputs: Iterable[NodeEstimate]) -> list[NodePoses]:
        """Record ``outputs``; the nodes among them that left the window, in order (what a
        writer of the poses appends)."""
        done = []
        for out in outputs:
            t = self.tracks[out.robot]
            if not out.smoothed:
                t.made[out.node] = out.pose
                continue
            filtered = t.made.pop(out.node, out.pose)
            t.smoothed_ns.append(out.stamp_ns)
            t.smoothed.extend(out.pose)
            t.filtered.extend(filtered)
            done.append(NodePoses(out.robot, out.stamp_ns, out.pose, filtered))
            if out.leds is not None and len(out.leds):
                t.led_node.extend([len(t.smoothed_ns) - 1] * len(out.leds))
                t.led_world.extend(out.leds.led_world.ravel().tolist())
                t.led_foot.extend(out.leds.footprint_base.ravel().tolist())
                t.led_active.extend(out.leds.active.astype(np.int8).tolist())
        return done

    def estimates(self) -> tuple[Estimates, Estimates]:
        """(smoothed ``online``, ``online-filtered``), with the estimator's info."""
        est = self.estimator
        robots = {}
        smoothed: dict[str, tuple[FloatArray, FloatArray | None]] = {}
        filtered: dict[str, tuple[FloatArray, FloatArray | None]] = {}
        jumps: dict[str, list[health.Relocalization]] = {}
        for name, t in self.tracks.items():
            robots[name], P, F = self._robot(name, t)
            if P is None or F is None:
                continue
            smoothed[name], filtered[name] = (P, None), (F, None)
            jumps[name] = [health.smoothed_back(j, robots[name].stamps_ns, P[:, :2], F[:, :2])
                           for j in est.gates.logs[name].history]
        problem = Problem(robots, est.problem.noise, est.problem.settings, est.problem.cameras,
                          {}, [])
        info = est.info()
        history = {name: log.history for name, log in est.gates.logs.items()}
        return (Estimates("online", results_from(problem, smoothed, jumps), info),
                Estimates("online-filtered", results_from(problem, filtered, history),
                          dict(info)))

    def _robot(self, name: str, t: _RobotTrack
               ) -> tuple[RobotNodes, FloatArray | None, FloatArray | None]:
        shell = self.estimator.robots[name].shell
        stamps = np.frombuffer(t.smoothed_ns, np.int64) if t.smoothed_ns else np.zeros(
            0, np.int64)
        n_led = len(t.led_node)
        # What the output folder does not read (the measurements themselves, the odometry):
        # read-only zero-stride views of one value, no memory per row.
        no_ints = np.broadcast_to(np.zeros((), np.int64), (n_led,))
        leds = LedMeasurements(
            np.frombuffer(t.led_node, np.int64) if n_led else np.zeros(0, np.int64),
            np.frombuffer(t.led_world, np.float64).reshape(n_led, 3) if n_led else
            np.zeros((0, 3)), no_ints, np.broadcast_to(np.zeros(()), (n_led, 2)),
            np.broadcast_to(np.eye(2), (n_led, 2, 2)),
            np.frombuffer(t.led_foot, np.float64).reshape(n_led, 2) if n_led else
            np.zeros((0, 2)), no_ints,
            np.frombuffer(t.led_active, np.int8).astype(bool) if n_led else np.zeros(0, bool))
        r = RobotNodes(name, shell.index, stamps.copy(),
                       np.broadcast_to(np.zeros(()), (len(stamps), 3)), leds, shell.root,
                       shell.T_root_odom, shell.calibration.copy(), rejected=shell.rejected)
        if not len(stamps):
            r.observable = False
            r.reason = self.estimator.unlocalized_reason(name)
            return r, None, None
        P = np.frombuffer(t.smoothed, np.float64).reshape(-1, 3).copy()
        F = np.frombuffer(t.filtered, np.float64).reshape(-1, 3).copy()
        return r, P, F


class ClockCheck:
    """Header stamps against when the messages arrived (the log's ``log_time``, or the wall
    clock live): one warning, at the end, if they disagree by more than ``threshold_s``."""

    def __init__(self, arrival: str = "log_time", threshold_s: float = CLOCK_WARN_S) -> None:
        self.arrival = arrival
        self.threshold_ns = round(threshold_s * 1e9)
        self.count = 0
        self.off = 0
        self.sum_ns = 0
        self.lo_ns: int | None = None
        self.hi_ns: int | None = None
        self.first_topic = ""

    def add(self, topic: str, stamp_ns: int, arrival_ns: int) -> None:
        d = arrival_ns - stamp_ns
        self.count += 1
        if abs(d) <= self.threshold_ns:
            return
        if not self.off:
            self.first_topic = topic
        self.off += 1
        self.sum_ns += d
        self.lo_ns = d if self.lo_ns is None else min(self.lo_ns, d)
        self.hi_ns = d if self.hi_ns is None else max(self.hi_ns, d)

    def warning(self, source: str) -> str | None:
        if not self.off:
            return None
        assert self.lo_ns is not None and self.hi_ns is not None
        return (f"{source}: {self.arrival} is {self.sum_ns / self.off * 1e-9:+.3f} s from "
                f"header.stamp on average ({self.lo_ns * 1e-9:+.3f} to "
                f"{self.hi_ns * 1e-9:+.3f} s) in {self.off} of {self.count} messages (first "
                f"on {self.first_topic}), beyond {self.threshold_ns * 1e-9:g} s; they were "
                "processed by header.stamp")


@dataclass
class OnlineResult:
    """``filtered``: estimate available at each node's time; ``smoothed``: final estimate;
    ``latencies_s`` (U,): wall time of each update; ``update_stamps_ns`` (U,) their times."""

    filtered: Estimates
    smoothed: Estimates
    latencies_s: FloatArray
    update_stamps_ns: NDArray[np.int64]


def run_online(observations: Observations, *, fixed_lag_s: float | None = None,
               refit_after_s: float = 0.0, progress: Callable[[float], None] | None = None,
               covariances: bool = True) -> OnlineResult:
    """Collected ``observations`` replayed through the streaming estimator in stamp order
    (see :func:`replay_records`); ``fixed_lag_s`` None takes the scenario's. A replay has
    time to wait for each calibration refit: by default it applies where it started
    (``refit_after_s``: as live, ``REFIT_APPLY_AFTER_S``). ``covariances``: the smoothed
    poses' marginal covariances (full history only)."""
    estimator = StreamingEstimator(observations.scenario, fixed_lag_s=fixed_lag_s,
                                   refit_after_s=refit_after_s)
    recorder = OnlineRecorder(estimator)
    total = sum(len(ro.odometry.stamps_ns) + len(ro.leds)
                for ro in observations.robots.values())
    for count, record in enumerate(replay_records(observations)):
        estimator.add(record)
        recorder.take(estimator.take_outputs())
        if progress is not None and count % 2000 == 0:
            progress(count / max(1, total))
    estimator.finish()
    recorder.take(estimator.take_outputs())
    smoothed, filtered = recorder.estimates()
    for name, C in (estimator.smoothed_covariances() if covariances else {}).items():
        res = smoothed.robots[name]
        res.trajectory = replace(res.trajectory, covariances=C)
    return OnlineResult(filtered, smoothed, np.array(estimator.latencies_s, np.float64),
                        np.array(estimator.update_stamps_ns, np.int64))


def run_streaming(observations: Observations, fixed_lag_s: float | None = None
                  ) -> tuple[Estimates, Estimates]:
    """(smoothed, filtered) estimates of :func:`run_online` with the calibration refits
    applied as live mode does: what ``vo-mrcl online`` gives on the same log."""
    result = run_online(observations, fixed_lag_s=fixed_lag_s,
                        refit_after_s=REFIT_APPLY_AFTER_S, covariances=False)
    return result.smoothed, result.filtered
