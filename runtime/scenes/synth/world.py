"""The simulated world of one scene: the ego's drive along the road, traffic, scenery and light.
Motion is sampled every DT seconds; keyframe k (every 0.5 s) is grid index 1 + SUB * k."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.core.geometry import make_transform, yaw_to_matrix
from runtime.scenes.synth.road import Road, make_road
from runtime.scenes.synth.scenery import place_props
from runtime.scenes.synth.traffic import ANNOTATION_RANGE, DT, SUB, Traffic

__all__ = ["ANNOTATION_RANGE", "DT", "SUB", "Weather", "World", "simulate_world"]


@dataclass(frozen=True)
class Weather:
    sun_dir: np.ndarray  # [G, 3] unit vector towards the sun, world
    sun: np.ndarray  # [G] direct light intensity
    ambient: np.ndarray  # [G] sky light intensity
    sky_top: np.ndarray  # [3] BGR
    haze: np.ndarray  # [3] BGR at the horizon, also the fog colour
    fog_distance: float  # metres at which fog reaches 63 %
    materials: dict  # ground material -> BGR albedo
    exposure: np.ndarray  # [6] per-camera gain


@dataclass(frozen=True)
class World:
    frames: int
    road: Road
    ego_s: np.ndarray  # [G]
    ego_xy: np.ndarray  # [G, 2]
    ego_yaw: np.ndarray  # [G]
    actors: list
    props: list
    weather: Weather

    def grid_index(self, k: int) -> int:
        return 1 + SUB * k

    def ego_to_world(self, k: int) -> np.ndarray:
        j = self.grid_index(k)
        return make_transform(yaw_to_matrix(self.ego_yaw[j]), [self.ego_xy[j, 0], self.ego_xy[j, 1], 0.0])


def _ego_s(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Arc length of the ego over the grid: cruise at 5-12 m/s, sometimes a stop, sometimes a start from rest."""
    cruise = rng.uniform(5.0, 12.0)
    target = cruise * (1 + 0.08 * np.sin(2 * np.pi * t / rng.uniform(6, 20) + rng.uniform(0, 2 * np.pi)))
    brake, accel = rng.uniform(1.5, 3.0), rng.uniform(1.0, 2.5)
    mode = rng.choice(3, p=[0.55, 0.3, 0.15])
    if mode == 1:  # stop: brake at t_b, wait, drive on
        t_b = rng.uniform(1.5, max(1.6, 0.6 * t[-1]))
        target[(t >= t_b) & (t < t_b + cruise / brake + rng.uniform(2.0, 6.0))] = 0.0
    elif mode == 2:  # start from rest
        target[t < rng.uniform(0.3, 2.0)] = 0.0
    v = np.empty_like(t)
    v[0] = target[0]
    for j in range(1, len(t)):
        v[j] = v[j - 1] + np.clip(target[j - 1] - v[j - 1], -brake * DT, accel * DT)
    s = np.concatenate([[0.0], np.cumsum(v[:-1]) * DT])
    return s - s[1]


def _weather(rng: np.random.Generator, t: np.ndarray) -> Weather:
    az = rng.uniform(0, 2 * np.pi) + np.radians(rng.choice([-1, 1]) * rng.uniform(0.2, 1.0)) * t
    el = np.clip(np.radians(rng.uniform(15.0, 65.0) + rng.uniform(-0.3, 0.3) * t), np.radians(8), np.radians(75))
    sun_dir = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    cloud = 0.5 + 0.5 * np.sin(2 * np.pi * t / rng.uniform(8.0, 30.0) + rng.uniform(0, 2 * np.pi))
    overcast = rng.uniform(0.0, 0.6)
    sun = rng.uniform(0.75, 1.1) * (1 - overcast) * (1 - rng.uniform(0.05, 0.35) * cloud)
    ambient = np.full_like(t, rng.uniform(0.35, 0.5)) * (1 + 0.3 * overcast)
    blue = np.array([0.85, 0.62, 0.4])
    grey = np.array([0.78, 0.76, 0.74])
    sky_top = blue * (1 - overcast) + grey * overcast
    haze = np.array([0.86, 0.84, 0.82]) * rng.uniform(0.85, 1.0)
    grass = np.array([0.22, 0.42, 0.32]) * rng.uniform(0.8, 1.2, 3)
    materials = {"grass": grass, "sidewalk": np.array([0.6, 0.61, 0.62]) * rng.uniform(0.85, 1.1),
                 "asphalt": np.array([0.3, 0.29, 0.28]) * rng.uniform(0.75, 1.2), "paint": np.array([0.85, 0.86, 0.86]),
                 "yellow": np.array([0.15, 0.65, 0.85])}
    return Weather(sun_dir, sun, ambient, sky_top, haze, float(rng.uniform(120.0, 320.0)), materials,
                   rng.uniform(0.92, 1.08, size=6))


def simulate_world(rng: np.random.Generator, frames: int) -> World:
    """One scene's world over `frames` keyframes: 10 to 40 actors, each annotated at one keyframe or more."""
    t = (np.arange((frames - 1) * SUB + 3) - 1) * DT
    ego_s = _ego_s(rng, t)
    road = make_road(rng, ego_s.min() - 300.0, ego_s.max() + 300.0)
    ego_xy, ego_yaw = road.pose(ego_s, 0.0)
    props = place_props(rng, road, ego_s.min() - 160.0, ego_s.max() + 160.0)
    pop = Traffic(rng, road, t, ego_s, ego_xy, ego_yaw, frames, [p.footprint for p in props])
    want = int(rng.integers(10, 41))
    behaviours = [pop.lane, pop.follow, pop.parked, pop.walker, pop.crosser, pop.cyclist,
                  lambda: pop.cross_traffic(False), lambda: pop.cross_traffic(True)]
    weights = rng.dirichlet(np.array([3.0, 1.5, 3.0, 2.5, 1.2, 0.8, 1.0, 0.6]) * 2.0)
    for _ in range(60 * want):
        if len(pop.actors) >= want:
            break
        behaviours[rng.choice(len(behaviours), p=weights)]()
    actors = pop.actors[:want]
    return World(frames, road, ego_s, ego_xy, ego_yaw, actors, props, _weather(rng, t))
