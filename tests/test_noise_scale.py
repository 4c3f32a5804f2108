"""Noise scales from the data: the leverage-corrected median of whitened residuals recovers the
ratio of the true to the modelled noise (by hand, and on generated logs)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

from vo_mrcl import observation_sim as gs
from vo_mrcl.batch import smooth_graph
from vo_mrcl.noise_scale import MIN_FACTORS, robust_scale


def test_robust_scale_by_hand() -> None:
    rng = np.random.default_rng(0)
    # Residuals of factors that absorbed a share h of their error: |r|^2 ~ s^2 chi2 * (m - h)/m.
    for dof, s, h in [(2, 0.5, 0.0), (2, 2.0, 0.6), (3, 1.3, 1.5)]:
        q = s * s * chi2.rvs(dof, size=4000, random_state=rng) * (dof - h) / dof
        assert robust_scale(q, np.full(4000, h), dof) == pytest.approx(s, rel=0.05)
    # Absorbed factors carry no information: left out, and too few is no estimate.
    assert robust_scale(np.ones(100), np.full(100, 1.9), 2) is None
    assert robust_scale(np.ones(MIN_FACTORS - 1), np.zeros(MIN_FACTORS - 1), 2) is None


@pytest.mark.parametrize("claimed", [0.5, 1.0, 2.0])
def test_led_scale_is_the_true_over_the_claimed_pixel_noise(claimed: float) -> None:
    # The simulator's pixel noise is 0.5 px; the messages claim `claimed` times that.
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=5), seed=5)
    robots = {}
    for name, ro in obs.robots.items():
        leds = [dataclasses.replace(o, pixel_covariance=tuple(np.asarray(o.pixel_covariance)
                                                              * claimed ** 2))
                for o in ro.leds]
        robots[name] = dataclasses.replace(ro, leds=leds)
    noise = dataclasses.replace(sc.noise, pixel_sigma_floor=0.0)
    obs = dataclasses.replace(obs, robots=robots,
                              scenario=dataclasses.replace(sc, noise=noise))
    scales = smooth_graph(obs).info["noise_scales"]
    for name in obs.robots:
        # One-shot (the odometry model is not re-estimated with it): within 25 %.
        assert scales[name]["led"] == pytest.approx(1.0 / claimed, rel=0.25), scales


def test_odometry_scale_follows_the_modelled_odometry_noise() -> None:
    sc = gs.scenario(2)
    obs = gs.simulate(sc, gs.moving_paths(2, 40.0, seed=6), seed=6, wheel_noise=0.004)
    n = sc.noise
    half = dataclasses.replace(n, **{f: getattr(n, f) / 2 for f in (
        "odom_sigma_xy_per_sqrt_m", "odom_sigma_yaw_per_sqrt_m", "odom_sigma_yaw_per_sqrt_rad",
        "odom_sigma_lateral_per_sqrt_m", "odom_sigma_xy_floor", "odom_sigma_yaw_floor")})
    a = smooth_graph(obs).info["noise_scales"]
    b = smooth_graph(dataclasses.replace(
        obs, scenario=dataclasses.replace(sc, noise=half))).info["noise_scales"]
    for name in obs.robots:
        # Halving the modelled sigmas calls for twice the scale; one-shot (the LED scale moves
        # with it, and is not re-estimated jointly) it comes out at 1.6-1.7.
        assert 1.4 < b[name]["odometry"] / a[name]["odometry"] < 2.2, (a, b)
