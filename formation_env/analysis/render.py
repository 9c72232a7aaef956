"""Top-down renderer for the formation env: ``human`` (a pygame window) and ``rgb_array``.

pygame-ce is imported only when the first frame is drawn, so ``import formation_env`` stays
cheap and envs created with ``render_mode=None`` never load it.  Without a display (no
``DISPLAY`` / ``WAYLAND_DISPLAY`` on Linux) SDL's ``dummy`` video driver is selected, so both
modes run headless.

What is drawn: the zones, shaded in their specialist's colour and labelled
``name: task (specialist)`` (the active zone outlined); the leader path; each robot's trail
(the last ``TRAIL_LENGTH`` positions of its reference point); each robot's reference (hollow
ring) joined to it by a thin line; the robots as discs of ``body_radius`` around the axle
midpoint in their scenario colours, with a heading marker and a dot at the reference point
``P``; a gold ring around the leader; a cross at the formation centre; and a status line.
"""

from __future__ import annotations

import os
import sys
from collections import deque

import numpy as np

from formation_env import extras
from formation_env.core import robot, zones

WIDTH = 900  # px
MIN_HEIGHT, MAX_HEIGHT = 300, 900  # px; the height follows the world's aspect ratio
MARGIN = 1.5  # m of world shown around zones, path and start poses
PATH_SAMPLES = 400
TRAIL_LENGTH = 1000  # positions kept per robot (bounded memory)
FALLBACK_COLOR = (128, 128, 128)
BACKGROUND = (255, 255, 255)
INK = (30, 30, 30)
PATH_COLOR = (170, 170, 170)
LEADER_RING = (230, 170, 0)
ZONE_TINT = 0.82  # how far a zone's shade is blended towards white
TRAIL_TINT = 0.45
FONT_SIZE = 18


def _needs_dummy_video() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    return not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _blend(rgb, amount):
    """Mix ``rgb`` towards white by ``amount`` in [0, 1]."""
    return tuple(int(round(c + (255 - c) * amount)) for c in rgb)


class Renderer:
    """Draws one environment of a :class:`~formation_env.core.simulation.Simulation`.

    ``record(sim)`` appends the robots' positions to the trails (the env calls it every step
    while a render mode is set); ``draw(sim)`` returns an ``H x W x 3`` uint8 frame in
    ``rgb_array`` mode and shows it (returning ``None``) in ``human`` mode.
    """

    def __init__(self, scenario, render_mode: str, fps: int = 20, width: int = WIDTH):
        if render_mode not in ("human", "rgb_array"):
            raise ValueError(f"render_mode: expected 'human' or 'rgb_array', got {render_mode!r}")
        extras.check("pygame", purpose=f"render_mode={render_mode!r}")  # here, not mid-run
        self.scenario = scenario
        self.render_mode = render_mode
        self.fps = fps
        n = scenario.num_robots
        self.trails = [deque(maxlen=TRAIL_LENGTH) for _ in range(n)]
        path = scenario.make_path()
        t = np.linspace(0.0, scenario.episode_time, PATH_SAMPLES)
        self._path_points = path(t)[0]
        self._set_view(width)
        self._pygame = None  # loaded on the first draw
        self._surface = self._window = self._clock = self._font = None

    def _set_view(self, width):
        """World-to-pixel map fitting zones, path and start poses, y up, aspect kept."""
        s = self.scenario
        pts = [self._path_points]
        for z in s.zones:
            pts.append(np.array([[z.x, z.y], [z.x + z.width, z.y + z.height]]))
        starts = [r.start[:2] for r in s.robots if r.start is not None]
        if starts:
            pts.append(np.array(starts))
        pts = np.concatenate(pts)
        lo, hi = pts.min(0) - MARGIN, pts.max(0) + MARGIN
        span = np.maximum(hi - lo, 1.0)
        height = int(np.clip(round(width * span[1] / span[0]), MIN_HEIGHT, MAX_HEIGHT))
        self.size = (int(width), height)
        self.scale = min(width / span[0], height / span[1])  # px per metre
        centre = (lo + hi) / 2.0
        self._origin = np.array([width / 2.0, height / 2.0]) - centre * [self.scale, -self.scale]

    def to_pixels(self, xy):
        """World metres ``(..., 2)`` -> integer pixel coordinates ``(..., 2)``."""
        xy = np.asarray(xy, dtype=float)
        px = self._origin + xy * np.array([self.scale, -self.scale])
        return np.rint(px).astype(int)

    def reset(self):
        for trail in self.trails:
            trail.clear()

    def record(self, sim, env_index: int = 0):
        for trail, p in zip(self.trails, sim.state[env_index, :, :2].tolist(), strict=True):
            trail.append(p)

    # --- pygame ----------------------------------------------------------------------------------

    def _load(self):
        if _needs_dummy_video():
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        pygame = extras.require("pygame", f"render_mode={self.render_mode!r}")

        self._pygame = pygame
        pygame.font.init()
        self._font = pygame.font.Font(None, FONT_SIZE)
        self._surface = pygame.Surface(self.size)
        self._colors = [self._color(r.color) for r in self.scenario.robots]
        if self.render_mode == "human":
            pygame.display.init()
            self._window = pygame.display.set_mode(self.size)
            pygame.display.set_caption(f"formation_env: {self.scenario.name}")
            self._clock = pygame.time.Clock()

    def _color(self, name):
        try:
            c = self._pygame.Color(name)
        except (ValueError, TypeError):
            return FALLBACK_COLOR
        return (c.r, c.g, c.b)

    def close(self):
        if self._window is not None:
            self._pygame.display.quit()
            self._window = None

    # --- drawing ---------------------------------------------------------------------------------

    def draw(self, sim, env_index: int = 0):
        if self._pygame is None:
            self._load()
        pg, surf = self._pygame, self._surface
        b = env_index
        s = self.scenario
        surf.fill(BACKGROUND)
        self._draw_zones(surf, int(sim.active_zone[b]))
        pg.draw.lines(surf, PATH_COLOR, False, self.to_pixels(self._path_points).tolist(), 1)

        state = sim.state[b]
        pose_r, _ = sim.references(slice(b, b + 1))
        refs = self.to_pixels(pose_r[0, :, :2])
        points = self.to_pixels(state[:, :2])
        bodies = self.to_pixels(robot.axle_midpoint(state, s.model.d))
        radius = max(int(round(s.model.body_radius * self.scale)), 3)
        leader = int(sim.leader[b])

        for trail, color in zip(self.trails, self._colors, strict=True):
            if len(trail) > 1:
                pg.draw.lines(surf, _blend(color, TRAIL_TINT), False,
                              self.to_pixels(list(trail)).tolist(), 2)
        for i, color in enumerate(self._colors):
            pg.draw.line(surf, color, points[i], refs[i], 1)
            pg.draw.circle(surf, color, refs[i], 5, 2)
        for i, color in enumerate(self._colors):
            if i == leader:
                pg.draw.circle(surf, LEADER_RING, bodies[i], radius + 5, 4)
            pg.draw.circle(surf, color, bodies[i], radius)
            pg.draw.circle(surf, INK, bodies[i], radius, 1)
            pg.draw.line(surf, INK, bodies[i], points[i], 3)  # heading: axle -> P
            pg.draw.circle(surf, INK, points[i], 3)
            label = s.robots[i].name + (" (leader)" if i == leader else "")
            surf.blit(self._font.render(label, True, INK), bodies[i] + [radius + 4, -radius - 4])

        cx, cy = self.to_pixels(zones.formation_centre(state[:, :2]))
        pg.draw.line(surf, INK, (cx - 6, cy), (cx + 6, cy), 2)
        pg.draw.line(surf, INK, (cx, cy - 6), (cx, cy + 6), 2)

        zone = int(sim.current_zone[b])
        zone_name = s.zones[zone].name if zone != zones.NO_ZONE else "-"
        status = (f"{s.name}   t = {sim.time[b]:6.2f} s   zone: {zone_name}   "
                  f"leader: robot_{leader} ({s.robots[leader].name})")
        surf.blit(self._font.render(status, True, INK), (8, self.size[1] - FONT_SIZE))

        if self.render_mode == "human":
            self._window.blit(surf, (0, 0))
            pg.event.pump()
            pg.display.flip()
            self._clock.tick(self.fps)
            return None
        return np.ascontiguousarray(pg.surfarray.array3d(surf).transpose(1, 0, 2))

    def _draw_zones(self, surf, active):
        pg = self._pygame
        for k, z in enumerate(self.scenario.zones):
            (x0, y1), (x1, y0) = self.to_pixels([[z.x, z.y], [z.x + z.width, z.y + z.height]])
            rect = pg.Rect(x0, y0, x1 - x0, y1 - y0)
            color = self._colors[z.leader]
            pg.draw.rect(surf, _blend(color, ZONE_TINT), rect)
            pg.draw.rect(surf, color if k == active else PATH_COLOR, rect, 3 if k == active else 1)
            label = f"{z.name}: {z.task} ({self.scenario.robots[z.leader].name})"
            surf.blit(self._font.render(label, True, INK), (x0 + 6, y0 + 6))
