"""Filter baseline (method ``ekf``): a centralized extended Kalman filter over all robots' poses.

The kind of estimator the cooperative-localization literature compares against: one state per
relative-pose tree of robots, the stacked states of every robot of the tree, with the full joint
covariance (so one robot's LED sighting corrects its partners through the correlations the
initial relative pose created). A robot's state is its planar pose T_world_base = (x, y, yaw)
plus three odometry calibration terms (``NS`` = 6): the distance and turn scale errors s, a and
the yaw drift per metre c, the first-order effect of wheel radius and separation errors (the
graph estimates the same kind of calibration by alternation). Unlinked robots are their own
tree and get their own filter.

- Propagation: each robot's odometry increment between consecutive node times (eqs. 6-8),
  corrected by (s, a, c) (:func:`propagate_state`), with the graph's sigmas
  (:func:`vo_mrcl.factors.odometry_sigmas`, from ``[noise]``) plus a relative term
  ``ODOM_RELATIVE_SIGMA`` for what the calibration terms do not model. The nodes between two
  LED updates of a tree are propagated at once (:func:`propagate_run`): the other robots'
  blocks only need to be current when an update uses the joint covariance.
- Update: every LED observation through the graph's measurement model (:mod:`vo_mrcl.factors`:
  pixels, eqs. 1-5, or ``position_camera`` as normalized coordinates), its analytic Jacobian
  moved from GTSAM's body-frame tangent to the filter's world-frame (x, y, yaw) error.
  Innovations whose squared Mahalanobis norm exceeds the chi-square quantile of
  ``[graph] gate_probability`` (2 dof) are rejected and counted. A robot whose LEDs fail the
  gate ``gating.LOST_AFTER_REJECTIONS`` times in a row after some passed is considered lost:
  its pose uncertainty is widened by ``gating.RELOCALIZE_SIGMA`` and its correlations dropped
  (counted in ``info['resets']``). A robot none of whose LEDs ever passed is not: its LEDs
  contradict its initial relative pose, and re-localizing onto them would trust them over it.
  A re-localization that moves the robot beyond its pre-loss uncertainty makes it
  ``degraded`` (:mod:`vo_mrcl.health`) until an LED at another place agrees with it.
- Initialization (how a filter gets the world frame when only single LEDs are seen): until it is
  initialized the tree's LED footprints are mapped through odometry and the initial relative
  poses into the root robot's odom frame; as soon as they cover two LED positions at least
  ``INIT_SPREAD_M`` apart, a robust 2-D alignment (Procrustes) to the map gives T_world_rootodom
  and the state of every robot; its covariance combines the alignment's residual (translation
  and yaw about the footprints' centroid) and the relative poses' sigmas (correlated through the
  shared alignment). Causal: only observations up to that time are used.

Output: the filtered pose (and covariance) at every node of every robot (the graph's node times:
LED times, camera frame middles and a steady fill) from the initialization on; earlier nodes
count as ``unsolved_times``. Nothing here looks at future data.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from vo_mrcl import factors, gating, health
from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.geometry import FloatArray, se2_between, se2_compose, wrap_angle
from vo_mrcl.graph import (
    LedMeasurements,
    _robust_alignment,
    footprint_misses,
    led_measurements,
    node_stamps,
)
from vo_mrcl.observations import Observations
from vo_mrcl.scenario import NoiseSettings, odom_frames_in_root

METHOD = "ekf"
ODOM_RELATIVE_SIGMA = 0.02  # relative odometry error (distance and turn) added as process noise
INIT_SPREAD_M = 0.2  # LED positions must span this much before the world frame is fixed
INIT_MIN_FOOTPRINTS = 6  # ... with at least this many footprints (the residual sets the sigma)
INIT_SIGMA_XY_MIN = 0.02  # m, floor of the initial alignment's translation sigma
INIT_SIGMA_YAW_MIN = 0.01  # rad, floor of its yaw sigma
NO_LED_GAP_NS = 500_000_000  # stretches longer than this without an LED are reported
NS = 6  # states per robot: x, y, yaw, distance scale error, turn scale error, yaw drift per m
CALIB_SIGMA = (0.05, 0.01, 0.2)  # prior sigmas: distance scale, turn scale (1), drift (rad/m)
CALIB_WALK_PER_SQRT_M = (1e-4, 1e-4, 1e-3)  # their random walk per sqrt(m) travelled
_CALIB_WALK_VAR = tuple(w * w for w in CALIB_WALK_PER_SQRT_M)  # variance per m
_EYE = np.eye(NS)
_TWO_PI = 2.0 * math.pi


def world_jacobian(H_body: FloatArray, yaw: float) -> FloatArray:
    """Jacobian (m, 3) wrt the world-frame error (dx, dy, dyaw) from GTSAM's body-tangent one.

    With x' = x * Exp([vx, vy, w]), to first order dx_world = R(yaw) (vx, vy), dyaw = w, so
    H_world = H_body blockdiag(R(yaw)^T, 1).
    """
    c, s = np.cos(yaw), np.sin(yaw)
    M = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return H_body.dot(M)


def measurement(pose: FloatArray, camera, kind: int, led_world: FloatArray, value: FloatArray
                ) -> tuple[FloatArray, FloatArray]:
    """Innovation z - h(pose) (2,) and the world-frame Jacobian (2, 3) of h of one LED
    measurement (kind 0: pixels, eqs. 1-5; kind 1: normalized position_camera)."""
    if kind == 0:
        pred = factors.pixel_error_one(pose, camera, led_world, value)
    else:
        pred = factors.normalized_error(pose, camera.T_base_camera, led_world, value)
    return -pred.value, world_jacobian(pred.H, float(pose[2]))


def propagate_jacobians(pose: FloatArray, inc: FloatArray) -> tuple[FloatArray, FloatArray]:
    """F = d(pose + inc)/d pose and G = d(pose + inc)/d inc (3, 3) of planar composition."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    F = np.array([[1.0, 0.0, -s * inc[0] - c * inc[1]],
                  [0.0, 1.0, c * inc[0] - s * inc[1]],
                  [0.0, 0.0, 1.0]])
    G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return F, G


def propagate_state(state: FloatArray, inc: FloatArray) -> tuple[FloatArray, FloatArray]:
    """One robot's state (6,) = (x, y, yaw, s, a, c) moved by a raw odometry increment (3,) and
    the (6, 6) Jacobian. The increment is corrected by the calibration states: translation
    scaled by (1 + s), turn scaled by (1 + a) plus c times the distance (wheel radius and
    separation errors to first order, as the graph's calibration); s, a, c are constant (their
    random walk is process noise). The per-step model that :func:`propagate_run` vectorizes."""
    d = float(np.hypot(inc[0], inc[1]))
    s, a, c = float(state[3]), float(state[4]), float(state[5])
    u = np.array([(1.0 + s) * inc[0], (1.0 + s) * inc[1], (1.0 + a) * inc[2] + c * d])
    F3, G = propagate_jacobians(state[:3], u)
    F = np.eye(NS)
    F[:3, :3] = F3
    F[:3, 3] = G @ np.array([inc[0], inc[1], 0.0])
    F[:3, 4] = G @ np.array([0.0, 0.0, inc[2]])
    F[:3, 5] = G @ np.array([0.0, 0.0, d])
    out = state.copy()
    out[:3] = se2_compose(state[:3], u)
    return out, F


def process_sigmas(inc: FloatArray, noise: NoiseSettings,
                   relative: float | None = None) -> FloatArray:
    """Sigmas (K, 3) of odometry increments (K, 3) in the body frame: the graph's plus the
    relative (systematic) term (default ``ODOM_RELATIVE_SIGMA``)."""
    if relative is None:
        relative = ODOM_RELATIVE_SIGMA
    d = np.hypot(inc[:, 0], inc[:, 1])
    sig = factors.odometry_sigmas(d, inc[:, 2], noise)
    extra = relative * np.stack([d, d, np.abs(inc[:, 2]) + d], axis=-1)
    return np.sqrt(sig ** 2 + extra ** 2)


def propagate_run(state: FloatArray, inc: FloatArray, q_sigma: FloatArray, P: FloatArray
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One robot moved along K odometry increments ``inc`` (K, 3) with body sigmas ``q_sigma``
    (K, 3) from ``state`` (6,) of covariance ``P`` (6, 6): the states (K, 6) and covariances
    (K, 6, 6) at the K nodes reached, and the transition Phi = F_K ... F_1 (6, 6) that carries
    the robot's correlations. The steps of :func:`propagate_state`, in scalars: most runs are a
    few nodes long (from one LED update to the next), where numpy's cost per call outweighs
    what vectorizing the run saves."""
    K = len(inc)
    s, a, c = float(state[3]), float(state[4]), float(state[5])
    x, y, yaw = float(state[0]), float(state[1]), float(state[2])
    poses = []
    covs = np.empty((K, NS, NS))
    F, Q = _EYE.copy(), np.zeros((NS, NS))
    w0, w1, w2 = _CALIB_WALK_VAR
    Phi = _EYE
    steps = zip(inc.tolist(), np.square(q_sigma).tolist(), strict=True)
    for j, ((ix, iy, iw), (q0, q1, q2)) in enumerate(steps):
        d = math.hypot(ix, iy)
        ux, uy, uw = (1.0 + s) * ix, (1.0 + s) * iy, (1.0 + a) * iw + c * d
        cos, sin = math.cos(yaw), math.sin(yaw)  # heading before the step
        dx, dy = cos * ux - sin * uy, sin * ux + cos * uy
        x, y, yaw = x + dx, y + dy, yaw + uw
        poses.append((x, y, (yaw + math.pi) % _TWO_PI - math.pi))  # wrap_angle, in floats
        F[0, 2], F[1, 2] = -dy, dx
        F[0, 3], F[1, 3] = cos * ix - sin * iy, sin * ix + cos * iy
        F[2, 4], F[2, 5] = iw, d
        # Body-frame increment noise R(heading) diag(q^2) R^T; the calibration walks with
        # distance.
        Q[0, 0] = cos * cos * q0 + sin * sin * q1
        Q[1, 1] = sin * sin * q0 + cos * cos * q1
        Q[0, 1] = Q[1, 0] = cos * sin * (q0 - q1)
        Q[2, 2] = q2
        Q[3, 3], Q[4, 4], Q[5, 5] = w0 * d, w1 * d, w2 * d
        # ndarray.dot: BLAS as `@`, at half its cost per call on these small matrices.
        P = F.dot(P).dot(F.T) + Q
        Phi = F.dot(Phi)
        covs[j] = P
    states = np.empty((K, NS))
    states[:, :3] = poses
    states[:, 3:] = state[3:]
    return states, covs, Phi


@dataclass
class _Robot:
    name: str
    stamps_ns: np.ndarray
    odom: FloatArray  # T_odom_base at the nodes (N, 3)
    leds: LedMeasurements
    rows: dict[int, list[int]]
    camera: object
    T_root_odom: FloatArray
    link_sigma: FloatArray
    log: health.RelocalizationLog  # its losses and re-localizations
    inc: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    q_sigma: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    out: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    out_cov: FloatArray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    cur: int = -1  # node the state refers to (-1: not started)
    pending: int = -1  # last node reached in time order (propagated at the tree's next update)
    rejected: int = 0
    streak: int = 0  # consecutive rejections
    updates: int = 0
    slot: int = 0  # index of the robot in its tree's state


@dataclass
class EkfResult:
    """The estimate and the wall time of every LED update after initialization (``latencies_s``
    (U,): the tree's propagation to it and the update, with ``update_stamps_ns`` (U,) their log
    times)."""

    estimates: Estimates
    latencies_s: FloatArray
    update_stamps_ns: np.ndarray


class _Tree:
    """The filter of one relative-pose tree."""

    def __init__(self, robots: list[_Robot], gate_chi2: float) -> None:
        self.robots = robots
        self.gate_chi2 = gate_chi2
        for k, r in enumerate(robots):
            r.slot = k
        n = NS * len(robots)
        self.x = np.zeros(n)
        self.P = np.zeros((n, n))
        self.ready = False
        self.src: list[FloatArray] = []  # footprints in the root's odom frame
        self.dst: list[FloatArray] = []  # their LEDs in world
        self.places: set[tuple[float, float]] = set()
        self.init_ns: int | None = None

    # -- initialization --

    def collect(self, r: _Robot, i: int, rows: list[int]) -> None:
        m = r.leds
        base = se2_compose(r.T_root_odom, r.odom[i])
        q = se2_compose(base, np.c_[m.footprint_base[rows], np.zeros(len(rows))])[:, :2]
        self.src.extend(q)
        self.dst.extend(m.led_world[rows, :2])
        self.places.update(tuple(np.round(m.led_world[j, :2], 3)) for j in rows)

    def try_init(self, stamp: int) -> bool:
        if len(self.places) < 2 or len(self.src) < INIT_MIN_FOOTPRINTS:
            return False
        D = np.asarray(self.dst)
        if np.ptp(D, axis=0).max() < INIT_SPREAD_M:
            return False
        S = np.asarray(self.src)
        T = _robust_alignment(S, D, None)
        if T is None:
            return False
        fitted = se2_compose(T, np.c_[S, np.zeros(len(S))])[:, :2]
        res = np.hypot(*(fitted - D).T)
        keep = res < max(0.15, 3.0 * float(np.median(res)))
        rms = float(np.sqrt(np.mean(res[keep] ** 2))) if keep.any() else float(res.mean())
        centre = D[keep].mean(axis=0) if keep.any() else D.mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum((D[keep] - centre) ** 2, axis=1)))) \
            if keep.any() else 0.0
        sig_w = np.array([max(INIT_SIGMA_XY_MIN, rms), max(INIT_SIGMA_XY_MIN, rms),
                          max(INIT_SIGMA_YAW_MIN, rms / max(spread, 0.1))])
        self.init_state(T, centre, sig_w)
        self.ready = True
        self.init_ns = stamp
        self.src, self.dst = [], []
        return True

    def init_state(self, T: FloatArray, centre: FloatArray, sig_w: FloatArray) -> None:
        """State and covariance of every robot from T_world_rootodom ``T`` (its error is a
        perturbation about ``centre`` with sigmas ``sig_w``) and the relative poses' sigmas."""
        C = np.array([centre[0], centre[1], 0.0])

        def pose_of(r: _Robot, dT: FloatArray, dL: FloatArray) -> FloatArray:
            # C dT C^-1 T: the alignment perturbed about the footprints' centroid.
            Tw = se2_compose(se2_compose(se2_compose(C, dT), -C), T)
            node = max(r.cur, 0)
            return se2_compose(se2_compose(Tw, r.T_root_odom + dL), r.odom[node])

        n = len(self.robots)
        J_w = np.zeros((NS * n, 3))
        J_l = np.zeros((NS * n, NS * n))
        eps = 1e-6
        for r in self.robots:
            k = NS * r.slot
            x0 = pose_of(r, np.zeros(3), np.zeros(3))
            self.x[k:k + 3] = x0
            self.x[k + 3:k + NS] = 0.0
            for j in range(3):
                d = np.zeros(3)
                d[j] = eps
                dp = pose_of(r, d, np.zeros(3)) - x0
                dp[2] = wrap_angle(dp[2])
                J_w[k:k + 3, j] = dp / eps
                dq = pose_of(r, np.zeros(3), d) - x0
                dq[2] = wrap_angle(dq[2])
                J_l[k:k + 3, k + j] = dq / eps
            r.cur = max(r.cur, 0)
        link_var = np.concatenate([np.r_[np.square(r.link_sigma), np.zeros(NS - 3)]
                                   for r in self.robots])
        calib = np.tile(np.r_[0.0, 0.0, 0.0, np.square(CALIB_SIGMA)], n)
        self.P = (J_w @ np.diag(sig_w ** 2) @ J_w.T + J_l @ np.diag(link_var) @ J_l.T
                  + np.diag(calib) + np.eye(NS * n) * 1e-10)

    # -- filter steps --

    def propagate(self, r: _Robot, i: int) -> None:
        """Move robot ``r``'s state from its current node to node ``i`` along its odometry; the
        nodes passed get their filtered state and covariance as output."""
        if i <= r.cur:
            return
        k, e = NS * r.slot, NS * (r.slot + 1)
        states, covs, Phi = propagate_run(self.x[k:e], r.inc[r.cur:i], r.q_sigma[r.cur:i],
                                          self.P[k:e, k:e])
        P = self.P
        P[k:e, :] = Phi.dot(P[k:e, :])
        P[:, k:e] = P[:, k:e].dot(Phi.T)
        P[k:e, k:e] = covs[-1]
        self.x[k:e] = states[-1]
        r.out[r.cur + 1:i + 1] = states[:, :3]
        r.out_cov[r.cur + 1:i + 1] = covs[:, :3, :3]
        r.cur = i

    def widen(self, r: _Robot) -> None:
        """The filter has lost robot ``r`` (its LEDs keep failing the gate after some passed, e.g.
        after a stretch of bad odometry): widen its uncertainty by ``gating.RELOCALIZE_SIGMA``
        and drop its correlations (block-diagonal stays positive semi-definite) so its next LEDs
        pass the gate and do not drag the other robots along."""
        k, e = NS * r.slot, NS * (r.slot + 1)
        r.log.lose(int(r.stamps_ns[r.cur]), float(np.trace(self.P[k:k + 2, k:k + 2])))
        block = self.P[k:e, k:e].copy()
        self.P[k:e, :] = 0.0
        self.P[:, k:e] = 0.0
        block[:3, :3] += np.diag(np.square(gating.RELOCALIZE_SIGMA))
        self.P[k:e, k:e] = block
        r.streak = 0

    def update(self, r: _Robot, i: int, rows: list[int]) -> None:
        k = NS * r.slot
        m = r.leds
        for j in rows:
            pose = self.x[k:k + 3]
            try:
                y, H = measurement(pose, r.camera, int(m.kind[j]), m.led_world[j], m.value[j])
            except ValueError:  # behind the camera from this pose: cannot be used
                r.rejected += 1
                m.active[j] = False
                continue
            PH = self.P[:, k:k + 3].dot(H.T)  # (n, 2)
            S = H.dot(PH[k:k + 3]) + m.cov[j]
            Si = _inverse2(S)
            d2 = float(y.dot(Si).dot(y))
            if not np.isfinite(d2) or d2 > self.gate_chi2:
                r.rejected += 1
                r.streak += 1
                m.active[j] = False
                continue
            r.streak = 0
            if r.log.lost:
                r.log.relocalize(int(r.stamps_ns[i]), _miss(r, pose, j), m.led_world[j, :2])
            elif r.log.awaiting_confirmation:
                r.log.confirm(int(r.stamps_ns[i]), m.led_world[j, None, :2],
                              np.array([_miss(r, pose, j)]))
            K = PH.dot(Si)  # (n, 2)
            self.x += K.dot(y)
            self.x[2::NS] = wrap_angle(self.x[2::NS])  # every robot's yaw moved
            self.P -= K.dot(PH.T)  # K S K'
            self.P = 0.5 * (self.P + self.P.T)
            r.updates += 1


def _inverse2(S: FloatArray) -> FloatArray:
    """Inverse of a 2 x 2 matrix (an innovation covariance), in closed form: numpy's general
    inverse costs several times more per call than the whole formula."""
    (a, b), (c, d) = S.tolist()
    det = a * d - b * c
    return np.array([[d / det, -b / det], [-c / det, a / det]])


def _miss(r: _Robot, pose: FloatArray, j: int) -> float:
    """Horizontal distance (m) between LED ``j`` and its footprint seen from ``pose``."""
    return float(np.hypot(*footprint_misses(r.leds, pose[None], np.array([j]))[0]))


def _robots(observations: Observations, gate_chi2: float) -> dict[str, list[_Robot]]:
    sc = observations.scenario
    roots = odom_frames_in_root(sc)
    trees: dict[str, list[_Robot]] = {}
    for robot in sc.robots:
        ro = observations.robots.get(robot.name)
        if ro is None:
            continue
        stamps = node_stamps(ro, sc.graph.node_rate_hz)
        odom = ro.odometry.pose_at(stamps)
        leds = led_measurements(ro, stamps, sc, sc.noise)
        rows: dict[int, list[int]] = {}
        for j, nd in enumerate(leds.node):
            rows.setdefault(int(nd), []).append(j)
        root, T_root_odom, sigma = roots[robot.name]
        r = _Robot(robot.name, stamps, odom, leds, rows, ro.camera, T_root_odom, sigma,
                   health.RelocalizationLog(gate_chi2))
        r.inc = se2_between(odom[:-1], odom[1:]) if len(odom) > 1 else np.zeros((0, 3))
        r.q_sigma = process_sigmas(r.inc, sc.noise)
        r.out = np.full((len(stamps), 3), np.nan)
        r.out_cov = np.full((len(stamps), 3, 3), np.nan)
        trees.setdefault(root, []).append(r)
    return trees


def run_ekf(observations: Observations, health_check: bool = True) -> EkfResult:
    """Run the filter over the observations in time order (see the module docstring).
    ``health_check``: robots whose LEDs disagree with the estimate over a window are
    ``degraded``, with their covariance widened there (:mod:`vo_mrcl.health`)."""
    t_start = time.perf_counter()
    gate = gating.chi2_threshold(observations.scenario.graph.gate_probability)
    trees = {root: _Tree(rs, gate) for root, rs in _robots(observations, gate).items()}
    latencies, update_ns = _filter(trees)
    results = _results(trees, health_check)
    lat = np.asarray(latencies)
    info: dict = {
        "total_s": time.perf_counter() - t_start, "steps": int(lat.size),
        "gate_chi2": gate, "odom_relative_sigma": ODOM_RELATIVE_SIGMA,
        "led_updates": {r.name: r.updates for tree in trees.values() for r in tree.robots},
        "rejected": {r.name: r.rejected for tree in trees.values() for r in tree.robots},
        "resets": {root: sum(r.log.losses for r in tree.robots) for root, tree in trees.items()},
        "initialized_ns": {root: tree.init_ns for root, tree in trees.items()},
        "poses": int(sum(len(res.trajectory) for res in results.values())),
    }
    if lat.size:
        info["latency_p50_s"] = float(np.median(lat))
        info["latency_p99_s"] = float(np.percentile(lat, 99))
    return EkfResult(Estimates(METHOD, results, info), lat, np.asarray(update_ns, np.int64))


def _filter(trees: dict[str, _Tree]) -> tuple[list[float], list[int]]:
    """Every robot's nodes in time order through its tree's filter: initialization, then
    propagation and LED updates; the wall time and log time of every update."""
    events: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (stamps_ns, owner, index)
    for tree in trees.values():
        for r in tree.robots:
            events.append((r.stamps_ns, np.full(len(r.stamps_ns), len(events)),
                           np.arange(len(r.stamps_ns))))
    owners = [(tree, r) for tree in trees.values() for r in tree.robots]
    latencies: list[float] = []
    update_ns: list[int] = []
    if events:
        t = np.concatenate([e[0] for e in events])
        who = np.concatenate([e[1] for e in events])
        idx = np.concatenate([e[2] for e in events])
        order = np.lexsort((who, t))
        for o in order:
            tree, r = owners[int(who[o])]
            i = int(idx[o])
            rows = r.rows.get(i, [])
            if not tree.ready:
                r.cur = i
                if rows:
                    tree.collect(r, i, rows)
                    tree.try_init(int(t[o]))
                if tree.ready:
                    k = NS * r.slot
                    r.out[i] = tree.x[k:k + 3]
                    r.out_cov[i] = tree.P[k:k + 3, k:k + 3]
                continue
            if not rows:
                r.pending = i
                continue
            # Propagation is linear in the other robots' blocks: every robot of the tree is
            # moved to its latest node only when an LED update needs the joint covariance.
            t0 = time.perf_counter()
            for other in tree.robots:
                tree.propagate(other, other.pending)
            tree.propagate(r, i)
            tree.update(r, i, rows)
            # Lost is drift after agreement: a robot none of whose LEDs ever agreed with its
            # initial relative pose has contradicting data, and keeps being gated.
            if r.streak >= gating.LOST_AFTER_REJECTIONS and r.updates:
                tree.widen(r)
            k = NS * r.slot
            r.out[i] = tree.x[k:k + 3]
            r.out_cov[i] = tree.P[k:k + 3, k:k + 3]
            latencies.append(time.perf_counter() - t0)
            update_ns.append(int(t[o]))
    for tree in trees.values():
        for r in tree.robots:
            if tree.ready:
                tree.propagate(r, r.pending)
    return latencies, update_ns


def _results(trees: dict[str, _Tree], health_check: bool) -> dict[str, RobotResult]:
    """Every robot's filtered trajectory from its tree's initialization on, or the reason it
    has none; ``health_check`` as in :func:`run_ekf`."""
    results: dict[str, RobotResult] = {}
    for tree in trees.values():
        places = {tuple(np.round(w[:2], 3)) for r in tree.robots for w in r.leds.led_world}
        for r in tree.robots:
            gaps = _no_led_intervals(r)
            done = np.all(np.isfinite(r.out), axis=1)
            if not tree.ready or not done.any():
                why = ("no LED observation" if not places else
                       "only one LED position seen (yaw about it is unobservable)"
                       if len(places) < 2 else "LED footprints never fixed the world frame")
                results[r.name] = RobotResult(
                    Trajectory.empty(r.name), status="unlocalized",
                    reason=f"{why} in robots {', '.join(x.name for x in tree.robots)}",
                    observation_times=len(r.stamps_ns), unsolved_times=len(r.stamps_ns),
                    rejected_observations=r.rejected, no_led_intervals_ns=gaps)
                continue
            spans, covs, why = np.zeros((0, 2), np.int64), r.out_cov, ""
            if health_check:
                spans, covs, why = health.degraded(r.stamps_ns, r.leds, r.out, r.out_cov,
                                                   r.log.history)
            P = r.out[done].copy()
            P[:, 2] = wrap_angle(P[:, 2])
            results[r.name] = RobotResult(
                Trajectory(r.name, r.stamps_ns[done].copy(), P, covs[done].copy()),
                status="degraded" if len(spans) else "ok", reason=why,
                observation_times=len(r.stamps_ns),
                unsolved_times=int(len(r.stamps_ns) - done.sum()),
                rejected_observations=r.rejected, no_led_intervals_ns=gaps,
                degraded_intervals_ns=spans)
    return results


def solve_ekf(observations: Observations, health_check: bool = True) -> Estimates:
    """The EKF baseline's estimate of every robot (method ``ekf``)."""
    return run_ekf(observations, health_check).estimates


def _no_led_intervals(r: _Robot) -> np.ndarray:
    if not len(r.stamps_ns):
        return np.zeros((0, 2), np.int64)
    t = np.unique(r.stamps_ns[r.leds.node])
    edges = np.concatenate([[r.stamps_ns[0]], t, [r.stamps_ns[-1]]])
    gaps = np.diff(edges)
    idx = np.flatnonzero(gaps > NO_LED_GAP_NS)
    return np.stack([edges[idx], edges[idx + 1]], axis=-1).astype(np.int64).reshape(-1, 2)
