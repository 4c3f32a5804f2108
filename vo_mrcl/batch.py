"""Batch smoothing (method ``graph``): the full factor graph solved by Gauss-Newton steps,
damped (Levenberg-Marquardt) where one does not lower the error.

With ``[graph] estimate_time_offset`` each camera's clock offset to its odometry is estimated
first and removed from the LED and frame stamps where significant (:mod:`vo_mrcl.time_offset`;
reported in ``info['time_offsets']``), so the trajectories are on the odometry's clock.

Each relative-pose tree of robots is an independent graph (nothing joins trees), so a tree that
cannot be localized is reported ``unlocalized`` without touching the others. The seed is a
forward pass of the EKF; each LED observation starts active if it passes the chi-square gate
against the seed and its covariance (:mod:`vo_mrcl.gating`). Per tree: solve, set each robot's
robust kernel width from the share of gross errors in its residuals, re-gate LED residuals at
``gate_sigma`` (in units of their spread) and refit the odometry calibration jointly with the
poses, which follow the step (``calibration_rounds`` times, solving between them); re-estimate
the odometry noise there and, where it changed, refit the calibration under it, gate again
from scratch after a warm-started solve (``odometry_noise_rounds``); then marginal covariances
for every pose.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import gtsam
import numpy as np

from vo_mrcl import health
from vo_mrcl.ekf import solve_ekf
from vo_mrcl.errors import EstimationError
from vo_mrcl.estimates import Estimates, RobotResult, Trajectory
from vo_mrcl.forked import Forked
from vo_mrcl.geometry import FloatArray, interpolate_se2, world_covariances, wrap_angle
from vo_mrcl.graph import (
    Problem,
    RobotNodes,
    build_problem,
    calibrate_installation,
    footprint_gate,
    led_places,
)
from vo_mrcl.noise_scale import (
    estimated_noise,
    kernel_widths,
    led_scales,
    odometry_variance_scales,
)
from vo_mrcl.observations import Observations
from vo_mrcl.time_offset import OffsetEstimate, align_clocks

Progress = Callable[[float], None]
NO_LED_GAP_NS = 500_000_000  # stretches longer than this without an LED are reported
CLOSED_FORM_MAX_GAP_NS = 50_000_000  # closed-form pose farther in time than this: not a seed
# Relative error tolerances of the solves: the last one, and the ones before (which feed a
# calibration step or a noise round). On the 2-robot robustness log a last solve to 1e-5
# instead moves no pose by more than 0.05 mm and costs two more iterations.
FINAL_TOL = 1e-4
INTERMEDIATE_TOL = 1e-3
ABSOLUTE_TOL = 1e-9  # error decrease below which a solve has converged
CALIBRATION_SIGNIFICANCE = 2.0  # standard errors by which a calibration term must differ from none
NOISE_CHANGE = 0.1  # a variance scale changing by less than this (relative) ends the noise rounds
CLOSED_FORM_AGREE_M = 0.3  # closed-form seed used where it agrees with the odometry seed
# The graphs are chains of poses (a few joined at their first): sequential elimination avoids
# a clique per pose, and takes about half of multifrontal's time per LM iteration.
LINEAR_SOLVER = "SEQUENTIAL_CHOLESKY"
# Trees of fewer poses compute their marginals in the process: a fork costs about 10 ms, the
# marginals of 2,000 poses about 50 ms.
FORK_MIN_POSES = 2000
# The share of a tree's pose marginals the child computes while this process makes the
# calibration system (half as long as the marginals) and then the rest.
CHILD_SHARE = 0.8


def closed_form_seeds(observations: Observations) -> dict[str, Trajectory]:
    """Closed-form trajectories of the robots the paper's method (eqs. 9-15) localizes;
    empty if :mod:`vo_mrcl.closed_form` is not available or fails."""
    try:
        from vo_mrcl.closed_form import solve_closed_form
    except ImportError:
        return {}
    try:
        est = solve_closed_form(observations)
    except Exception:
        return {}
    return {name: res.trajectory for name, res in est.robots.items()
            if res.status == "ok" and len(res.trajectory) >= 2}


def forward_seeds(observations: Observations) -> dict[str, Trajectory]:
    """Seeds from a forward pass of the EKF (:mod:`vo_mrcl.ekf`): causal, statistically gated
    and re-localizing, with the covariance that gates the batch's LED observations (not
    widened where its LEDs disagree with it: the batch's gate must not let those in)."""
    est = solve_ekf(observations, health_check=False)
    return {name: res.trajectory for name, res in est.robots.items()
            if res.status != "unlocalized" and len(res.trajectory)}


def _import_solvers() -> None:
    """Import what the calibration steps and the noise rounds use, scipy's sparse solver and
    special functions (half a second, most of it scipy's own start), while the EKF runs."""
    import scipy.sparse.linalg
    import scipy.special  # noqa: F401


def _seed_at(traj: Trajectory, stamps_ns: np.ndarray) -> FloatArray:
    P = interpolate_se2(traj.stamps_ns, traj.poses, stamps_ns)
    pos = np.searchsorted(traj.stamps_ns, stamps_ns).clip(1, len(traj) - 1)
    gap = np.minimum(np.abs(traj.stamps_ns[pos] - stamps_ns),
                     np.abs(stamps_ns - traj.stamps_ns[pos - 1]))
    P[gap > CLOSED_FORM_MAX_GAP_NS] = np.nan
    return P


def marginal_covariances(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                         robots: list[RobotNodes]) -> dict[str, FloatArray]:
    """Body-frame marginal covariances (N, 3, 3) of every pose, from one Bayes tree."""
    covs = pose_marginals(graph, values, [k for r in robots for k in r.keys])
    return _per_robot(covs, robots)


def pose_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list[int]
                   ) -> FloatArray:
    """Marginal covariances (K, 3, 3) of the poses ``keys``, from one Bayes tree."""
    if not keys:
        return np.zeros((0, 3, 3))
    marginals = gtsam.Marginals(graph, values)
    return np.stack([marginals.marginalCovariance(k) for k in keys])


def _per_robot(covs: FloatArray, robots: list[RobotNodes]) -> dict[str, FloatArray]:
    """``covs`` of every robot's keys in turn, split by robot."""
    if not robots:
        return {}
    ends = np.cumsum([len(r.keys) for r in robots])
    return {r.name: c for r, c in zip(robots, np.split(covs, ends[:-1]), strict=True)}


def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
        relative_tol: float = FINAL_TOL, info: dict | None = None) -> tuple[gtsam.Values, int]:
    """The solution from ``values`` and its iterations: Gauss-Newton steps while each lowers
    the error, Levenberg-Marquardt from the last of them where one does not. Near the optimum
    (every solve but the first starts at the one before) a Gauss-Newton step is what LM's
    would be, at three quarters of its cost (no damped copy of the linear system). ``info``
    gets the iterations added to ``lm_iterations`` and the wall time to ``lm_s``."""
    t = time.perf_counter()
    params = gtsam.GaussNewtonParams()
    params.setLinearSolverType(LINEAR_SOLVER)
    opt = gtsam.GaussNewtonOptimizer(graph, values, params)
    error, iterations = opt.error(), 0
    while iterations < max_iterations:
        try:
            opt.iterate()
        except RuntimeError as err:  # a rank-deficient system: LM's damping gets through
            if "ndetermin" not in str(err):
                raise
            new = math.nan
        else:
            new = opt.error()
        iterations += 1
        if not new <= error:  # also NaN: damp from the values before the step
            values, more = _damped(graph, values, max_iterations - iterations, relative_tol)
            iterations += more
            break
        # A copy: the optimizer's own values are freed by its next step.
        values = gtsam.Values(opt.values())
        if error - new <= max(relative_tol * error, ABSOLUTE_TOL):
            break
        error = new
    if info is not None:
        info["lm_iterations"] = info.get("lm_iterations", 0) + iterations
        info["lm_s"] = info.get("lm_s", 0.0) + time.perf_counter() - t
    return values, iterations


def _damped(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
            relative_tol: float) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt from ``values`` and its iterations (none left: ``values``)."""
    if max_iterations <= 0:
        return values, 0
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(ABSOLUTE_TOL)
    params.setLinearSolverType(LINEAR_SOLVER)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    return opt.optimize(), opt.iterations()


def _calibrate(sub: Problem, tree: list[RobotNodes], values: gtsam.Values
               ) -> gtsam.Values | None:
    """One joint calibration step of the tree's robots at the solution ``values``, from the LED
    observations outside the spans where the estimate disagrees with them
    (:func:`health.disagreeing`): a stretch of wrong ids the estimate partly followed would
    otherwise bend the calibration of the whole robot. Returns the poses the step predicts
    (:meth:`Problem.joint_step`: where the next solve lands, and a solution with the
    calibration applied for the next noise round), or None where LEDs were left out: those
    are in the next solve, the step's poses are of a graph without them."""
    active = {r.name: r.leds.active.copy() for r in tree}
    left_out = False
    for r in tree:
        out = health.disagreeing(r)
        left_out |= bool(np.any(r.leds.active & out))
        r.leds.active &= ~out
    try:
        step, predicted = sub.joint_step(sub.graph(), values, tree, CALIBRATION_SIGNIFICANCE)
    finally:
        for r in tree:
            r.leds.active = active[r.name]
    for r, d in zip(tree, step, strict=True):
        r.calibration = r.calibration + d
    return None if left_out else predicted


def _fit_kernel_widths(sub: Problem, tree: list[RobotNodes], values: gtsam.Values) -> bool:
    """Set each robot's robust kernel width from its residuals at ``values`` where the scenario
    asks for it (``robust_k_from_data``, with the Huber kernel: the width is Huber's); True if
    any width was set."""
    if not sub.settings.robust_k_from_data or sub.settings.robust_kernel.lower() != "huber":
        return False
    widths = kernel_widths(sub, tree, {r.name: sub.poses_from(values, r) for r in tree})
    for r in tree:
        r.robust_k = widths[r.name]
    sub.info.setdefault("robust_k", {}).update(widths)
    return any(k is not None for k in widths.values())


def _readmit(tree: list[RobotNodes]) -> None:
    """Every LED measurement back in, to be gated again at the next solution: after the
    odometry noise changed, the gates had decided under a noise model the data refuted
    (odometry noisier than claimed: the stretches the estimate could not follow were
    rejected, and would stay rejected at a solution without them)."""
    for r in tree:
        r.leds.active = np.ones(len(r.leds), bool)


def _noise_round(sub: Problem, tree: list[RobotNodes], graph: gtsam.NonlinearFactorGraph,
                 values: gtsam.Values) -> bool:
    """Re-estimate every robot's odometry variance scales at the solution; True if any
    changed by more than ``NOISE_CHANGE`` (then the solution must be redone). A robot whose
    estimate disagrees with its LEDs somewhere keeps its noise: the outliers it partly followed
    strain its whole solution, a looser odometry would let them pull harder and a stiffer one
    would carry them to the other robots."""
    t = time.perf_counter()
    robots = [r for r in tree if not health.disagreeing(r).any()]
    changed = False
    scales = odometry_variance_scales(sub, robots, graph, values)
    for r in robots:
        new = scales[r.name]
        if new is None:
            continue
        ratio = new / r.odometry_variance_scale
        changed |= bool(np.any(np.abs(np.log(ratio)) > math.log1p(NOISE_CHANGE)))
        r.odometry_variance_scale = new
    sub.info["noise_s"] = sub.info.get("noise_s", 0.0) + time.perf_counter() - t
    return changed


def solve_tree(problem: Problem, tree: list[RobotNodes], covariances: bool = True
               ) -> dict[str, tuple[FloatArray, FloatArray | None]]:
    """Solve one tree: LM, each robot's kernel width from its residuals, gate + calibrate
    (the poses following the step); then re-estimate the odometry noise there, calibrate under
    it, solve with every LED measurement and gate again, a few rounds; poses and world
    covariances."""
    names = {r.name for r in tree}
    sub = Problem({r.name: r for r in tree}, problem.noise, problem.settings, problem.cameras,
                  problem.seeds, [lk for lk in problem.links if lk[1] in names], problem.info,
                  installation=problem.installation)
    values = sub.values({r.name: problem.seeds[r.name] for r in tree})
    if sub.installation.enabled:
        values = calibrate_installation(sub, tree, values, lambda g, v: _lm(
            g, v, problem.settings.lm_max_iterations, INTERMEDIATE_TOL)[0])
    rounds = max(0, problem.settings.calibration_rounds)
    max_iterations = problem.settings.lm_max_iterations
    # Solves that feed a calibration step or a noise round need only a loose tolerance; the
    # last one is made to the final tolerance.
    graph = sub.graph()
    values, _ = _lm(graph, values, max_iterations, INTERMEDIATE_TOL, problem.info)
    if _fit_kernel_widths(sub, tree, values):
        graph = sub.graph()
    for k in range(rounds):
        if k:
            values, _ = _lm(graph, values, max_iterations, INTERMEDIATE_TOL, problem.info)
        sub.gate({r.name: sub.poses_from(values, r) for r in tree})
        predicted = _calibrate(sub, tree, values)
        graph = sub.graph()
        # The calibration step's poses are a first-order prediction: kept where they lower
        # the error at the new calibration, else solved for.
        values = predicted if predicted is not None and \
            graph.error(predicted) <= graph.error(values) else \
            _lm(graph, values, max_iterations, INTERMEDIATE_TOL, problem.info)[0]
    final = False  # whether ``values`` solve ``graph`` to the final tolerance
    noise_rounds = max(0, problem.settings.odometry_noise_rounds)
    for n in range(noise_rounds):
        if not _noise_round(sub, tree, graph, values):
            break
        if rounds:
            predicted = _calibrate(sub, tree, values)
            values = values if predicted is None else predicted
            _readmit(tree)
        graph = sub.graph()
        # The last round's solve is the final one unless its gate changes the graph.
        final = n + 1 == noise_rounds
        values, _ = _lm(graph, values, max_iterations,
                        FINAL_TOL if final else INTERMEDIATE_TOL, problem.info)
        if rounds and sub.gate({r.name: sub.poses_from(values, r) for r in tree}):
            graph = sub.graph()
            final = False
    if not final:
        values, _ = _lm(graph, values, max_iterations, FINAL_TOL, problem.info)
    poses = {r.name: sub.poses_from(values, r) for r in tree}
    covs = _finish(problem, sub, tree, graph, values, poses, covariances)
    return {r.name: (poses[r.name], covs.get(r.name)) for r in tree}


def _finish(problem: Problem, sub: Problem, tree: list[RobotNodes],
            graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
            poses: dict[str, FloatArray], covariances: bool) -> dict[str, FloatArray]:
    """After the last solve: the installation's report and, with ``covariances``, each
    robot's world covariances (the marginals plus the calibration's part) and LED noise
    scales. Most marginals go to the second core; the calibration system and the rest of
    them are made here meanwhile."""
    with_calibration = covariances and problem.settings.calibration_rounds > 0
    keys = [k for r in tree for k in r.keys]
    share = CHILD_SHARE if with_calibration else 0.5
    cut = round(share * len(keys)) if len(keys) >= FORK_MIN_POSES else len(keys)
    marginals = Forked(pose_marginals, graph, values, keys[:cut], in_child=cut < len(keys)) \
        if covariances else None
    try:
        if with_calibration or sub.installation.enabled:
            Y, schur, _ = sub.calibration_system(graph, values, tree)
            if sub.installation.enabled:
                sub.report_installation(schur, tree)
        if marginals is None:
            return {}
        t = time.perf_counter()  # what the covariances add after the calibration system
        own = pose_marginals(graph, values, keys[cut:])
        body = _per_robot(np.concatenate([marginals.result(), own]), tree)
    finally:
        if marginals is not None:
            marginals.close()
    if with_calibration:
        extra = sub.calibration_covariances(Y, schur, tree)
        body = {name: c + extra[name] for name, c in body.items()}
    covs = {name: world_covariances(poses[name], c) for name, c in body.items()}
    problem.info["marginals_s"] = problem.info.get("marginals_s", 0.0) + time.perf_counter() - t
    problem.info.setdefault("noise_scales", {}).update(
        {name: {"led": s} for name, s in led_scales(sub, tree, values, body).items()})
    return covs


class _IndeterminateError(Exception):
    """The tree's data do not determine it (internal: becomes a status)."""


def _solve(problem: Problem, tree: list[RobotNodes], covariances: bool
           ) -> dict[str, tuple[FloatArray, FloatArray | None]]:
    """:func:`solve_tree`, raising :class:`_IndeterminateError` when GTSAM finds the system
    indeterminate or the tree's active LEDs lie at fewer than two places, before or after the
    solve's own gating (a yaw no LED fixes would otherwise be reported as solved)."""
    if len(led_places(tree, active_only=True)) < 2:
        raise _IndeterminateError()
    try:
        solved = solve_tree(problem, tree, covariances)
    except RuntimeError as err:
        # GTSAM spells it "Indeterminant" in older and "Indeterminate" in newer releases.
        if "ndetermin" not in str(err):
            raise EstimationError(f"graph: the optimizer failed ({err})") from err
        raise _IndeterminateError() from err
    if len(led_places(tree, active_only=True)) < 2:
        raise _IndeterminateError()
    return solved


def _solve_from_alignment(observations: Observations, problem: Problem, tree: list[RobotNodes],
                          covariances: bool) -> dict[str, tuple[FloatArray, FloatArray | None]]:
    """Second chance for a tree the forward seed left undetermined (its gate can side with
    observations that contradict the relative poses, e.g. a robot whose every ID is wrong):
    the odometry alignment's seed with the footprint gate. Its robots replace the tree's in
    ``problem``; a tree still undetermined gets the reason."""
    names = {r.name for r in tree}
    fallback = build_problem(observations)
    tree = [r for r in fallback.robots.values() if r.name in names and r.observable]
    footprint_gate(fallback, tree, observations.scenario.graph.gate_distance_m)
    problem.robots.update({r.name: r for r in tree})
    try:
        return _solve(fallback, tree, covariances)
    except _IndeterminateError:
        for r in tree:
            r.reason = ("the graph is underdetermined (indeterminant linear system); "
                        "the LED observations do not fix this robot")
        return {}


def unlocalized_reason(r: RobotNodes) -> str:
    """Why ``r`` has no estimate; says so when the outlier gates rejected every LED of it."""
    reason = r.reason or "not solved"
    if r.rejected and r.rejected >= len(r.leds):
        return (f"all {r.rejected} LED observations were rejected as outliers, so nothing "
                "fixes this robot; check the LED ids against the map")
    return reason


def results_from(problem: Problem, solved: dict[str, tuple[FloatArray, FloatArray | None]],
                 relocalizations: dict[str, list[health.Relocalization]] | None = None
                 ) -> dict[str, RobotResult]:
    """RobotResults of every robot: solved ones with trajectories (``degraded`` where their LED
    observations disagree with them, or a filter re-localized them), the others unlocalized."""
    out = {}
    for name, r in problem.robots.items():
        gaps = r.no_led_intervals(NO_LED_GAP_NS) if len(r.stamps_ns) else np.zeros((0, 2),
                                                                                    np.int64)
        # A robot none of whose LED observations fit the estimate is not localized by them.
        if name not in solved or (len(r.leds) and not np.any(r.leds.active)):
            out[name] = RobotResult(Trajectory.empty(name), status="unlocalized",
                                    reason=unlocalized_reason(r),
                                    observation_times=len(r.stamps_ns),
                                    unsolved_times=len(r.stamps_ns),
                                    rejected_observations=r.rejected, no_led_intervals_ns=gaps)
            continue
        P, C = solved[name]
        P = P.copy()
        P[:, 2] = wrap_angle(P[:, 2])
        spans, C, why = health.degraded(r.stamps_ns, r.leds, P, C,
                                         (relocalizations or {}).get(name, []))
        out[name] = RobotResult(Trajectory(name, r.stamps_ns.copy(), P, C),
                                status="degraded" if len(spans) else "ok", reason=why,
                                observation_times=len(r.stamps_ns), unsolved_times=0,
                                rejected_observations=r.rejected, no_led_intervals_ns=gaps,
                                degraded_intervals_ns=spans)
    return out


def trees_of(problem: Problem) -> list[list[RobotNodes]]:
    trees: dict[str, list[RobotNodes]] = {}
    for r in problem.active:
        trees.setdefault(r.root, []).append(r)
    return list(trees.values())


def seeded_problem(observations: Observations) -> Problem:
    """The problem of method ``graph`` before any solve: seeded by the EKF's forward pass (whose
    covariance gates the LED observations), with the closed-form poses where they agree with it
    (within ``CLOSED_FORM_AGREE_M``). The EKF runs on the second core meanwhile."""
    odometry = sum(len(ro.odometry.stamps_ns) for ro in observations.robots.values())
    ekf = Forked(forward_seeds, observations, in_child=odometry >= FORK_MIN_POSES)
    try:
        _import_solvers()
        cf = closed_form_seeds(observations)
        seeds = ekf.result()
    finally:
        ekf.close()
    problem = build_problem(observations, seeds)
    for r in problem.active:
        if r.name in cf:
            P = _seed_at(cf[r.name], r.stamps_ns)
            own = problem.seeds[r.name]
            agree = np.all(np.isfinite(P), axis=1) & (
                np.hypot(*(P[:, :2] - own[:, :2]).T) < CLOSED_FORM_AGREE_M)
            own[agree] = P[agree]
            problem.info["closed_form_seeded_nodes"] = \
                problem.info.get("closed_form_seeded_nodes", 0) + int(agree.sum())
    problem.info["seed"] = "ekf+closed_form" if cf else "ekf"
    return problem


def solve_problem(observations: Observations, problem: Problem, *,
                  progress: Progress | None = None, covariances: bool = True) -> Estimates:
    """Solve every tree of a :func:`seeded_problem` (gating and calibrating as it goes: the
    robots' LED activity and calibration in ``problem`` are the final ones afterwards)."""
    t0 = time.perf_counter()
    solved: dict[str, tuple[FloatArray, FloatArray | None]] = {}
    trees = trees_of(problem)
    for i, tree in enumerate(trees):
        try:
            solved.update(_solve(problem, tree, covariances))
        except _IndeterminateError:
            solved.update(_solve_from_alignment(observations, problem, tree, covariances))
        if progress is not None:
            progress((i + 1) / len(trees))
    info = dict(problem.info)
    info.update({
        "solve_s": time.perf_counter() - t0,
        "poses": int(sum(len(r.stamps_ns) for r in problem.active)),
        "led_factors": int(sum(int(r.leds.active.sum()) for r in problem.active)),
        "calibration": {r.name: [float(v) for v in r.calibration] for r in problem.active},
        "odometry_noise": {r.name: estimated_noise(problem.noise, r.odometry_variance_scale)
                           for r in problem.active},
    })
    return Estimates("graph", results_from(problem, solved), info)


def smooth_graph(observations: Observations, *, progress: Progress | None = None,
                 covariances: bool = True) -> Estimates:
    """Batch factor-graph estimate of every robot (method ``graph``).

    Robots that nothing ties to the LED map get ``status='unlocalized'`` with the reason.
    """
    t0 = time.perf_counter()
    offsets: dict[str, OffsetEstimate] = {}
    if observations.scenario.graph.estimate_time_offset:
        observations, offsets = align_clocks(observations)
    problem = seeded_problem(observations)
    t_build = time.perf_counter()
    est = solve_problem(observations, problem, progress=progress, covariances=covariances)
    est.info.update({"build_s": t_build - t0, "total_s": time.perf_counter() - t0,
                     "time_offsets": {name: e.as_dict() for name, e in offsets.items()}})
    return est
