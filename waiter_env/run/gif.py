"""The animated GIF of a plan: the plan played in WaiterEnv, seen by a camera that follows the tray.

Each frame is ``Plant.render`` (TinyRenderer) from a camera aimed at the cups' centre, with its yaw
turned with the tray's bearing about the base, so the tray's top and its four coloured cups
(``plant.cups.CUP_RGBA``) stay in view however far the tray tilts. Drawn on it (PIL): the wrist path
r_W(s) (eq. 14) projected with the render's own view and projection matrices, hidden where the
depth buffer shows something in front of it (red: travelled, grey: ahead), the clock, the playback
speed and the tray's tilt. The GIF plays in real time by default: each frame lasts the simulated
time to the next one (divided by ``speed``, which is then printed on the frame); the last frame is
held for ``hold_s`` before the loop starts again.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..plant.simulation import Camera

GIF_FRAME_QUANTUM_S = 0.01  # GIF frame durations are whole centiseconds
TRAVELLED_RGB, AHEAD_RGB, MARK_RGB = (220, 40, 20), (70, 70, 80), (0, 0, 0)


@dataclass(frozen=True)
class GifConfig:
    """How the GIF is recorded.

    Attributes:
        size: (width, height) of a frame, px.
        every_steps: env control steps (10 ms each) between frames: a multiple of 10 ms per frame.
        speed: playback speed, 1.0 real time (0.5: half speed); a speed other than 1 is printed.
        distance_m: from the cups' centre to the camera, m.
        pitch_deg: the camera's pitch (negative: from above), deg.
        yaw_offset_deg: the camera's yaw against the line from the tray to the base, deg.
        hold_s: how long the last frame stays before the loop restarts, s.
    """

    size: tuple[int, int] = (560, 420)
    every_steps: int = 4
    speed: float = 1.0
    distance_m: float = 1.8
    pitch_deg: float = -62.0
    yaw_offset_deg: float = 30.0
    hold_s: float = 1.0

    def __post_init__(self):
        if self.every_steps < 1 or self.speed <= 0 or self.distance_m <= 0 or self.hold_s < 0:
            raise ValueError(f"GifConfig: every_steps >= 1, speed > 0, distance_m > 0 and hold_s >= 0, got {self}")
        if min(self.size) < 16:
            raise ValueError(f"GifConfig.size: at least 16 x 16 px, got {self.size}")


def follow_camera(plant, config: GifConfig) -> Camera:
    """A camera aimed at the cups' centre on the tray, its eye between the base and the tray turned
    by ``yaw_offset_deg``: the side of the tray the cups stand on, as the tray tilts towards the
    path's centre."""
    R, origin = plant.tray_pose()
    centre_E = np.mean(plant.cup_positions_E(), axis=0) if plant.cups.count else np.array([0.17, 0.0, 0.0])
    target = origin + R @ centre_E
    bearing = np.degrees(np.arctan2(target[1], target[0]))
    return Camera(target_m=tuple(float(v) for v in target), distance_m=config.distance_m,
                  yaw_deg=float(bearing - 90.0 + config.yaw_offset_deg), pitch_deg=config.pitch_deg)


def record_plan(plan, config: GifConfig = GifConfig(), feedforward: str = "nominal",
                identified_path: str | Path | None = None, progress: bool = False) -> tuple[list, list]:
    """Play ``plan`` (a Trajectory) in WaiterEnv's jerk mode and draw the annotated frames.

    Returns (frames, times): RGB frames (height, width, 3) uint8 and their simulated times, s.
    """
    from tqdm import tqdm

    from ..env.policies import PlannedTrajectoryPolicy
    from ..env.waiter import EnvConfig, WaiterEnv

    env_config = EnvConfig(render_size=config.size, feedforward=feedforward,
                           identified_path=None if identified_path is None else str(identified_path))
    env = WaiterEnv(plan.scenario(), render_mode="rgb_array", config=env_config)
    policy = PlannedTrajectoryPolicy(plan, env.control_dt_s, scenario=env.scenario)
    path = env.scenario.wrist_path()
    s_grid = np.linspace(0.0, 1.0, 400)
    path_m = path.position(s_grid)
    plant = env.backend.plant
    frames, times = [], []

    def snap(s_now: float) -> None:
        camera = follow_camera(plant, config)
        rgb, depth = plant.render(*config.size, camera, depth=True)
        R, _ = plant.tray_pose()
        tilt = float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))
        frames.append(annotate(rgb, depth, camera, path_m, s_grid, s_now, path.position(s_now),
                               plant.t_s, tilt, config.speed))
        times.append(plant.t_s)

    try:
        obs, _ = env.reset(seed=0, options=policy.reset_options())
        snap(float(obs[0]))
        steps = int(np.ceil(plan.t_e / env.control_dt_s)) + 20
        for k in tqdm(range(steps), desc="GIF frames", unit="step", leave=False, disable=not progress):
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            done = terminated or truncated or k == steps - 1
            if (k + 1) % config.every_steps == 0 or done:
                snap(float(obs[0]))
            if done:
                break
    finally:
        env.close()
    return frames, times


def annotate(rgb: np.ndarray, depth: np.ndarray, camera: Camera, path_m: np.ndarray, s_grid: np.ndarray,
             s_now: float, wrist_m: np.ndarray, t_s: float, tilt_deg: float, speed: float = 1.0) -> np.ndarray:
    """The frame with the wrist path (red up to ``s_now``, grey beyond; hidden behind the arm and
    the tray), a ring at the wrist's reference ``wrist_m``, the clock, the speed and the tilt."""
    from PIL import Image, ImageDraw

    height, width = rgb.shape[:2]
    image = Image.fromarray(rgb)
    draw = ImageDraw.Draw(image)
    px, point_depth = camera.project(path_m, width, height)
    shown = _unoccluded(px, point_depth, depth, camera)
    line = max(2, round(width / 200))
    for i in range(len(px) - 1):
        if shown[i] and shown[i + 1]:
            travelled = s_grid[i + 1] <= s_now
            draw.line([tuple(px[i]), tuple(px[i + 1])], fill=TRAVELLED_RGB if travelled else AHEAD_RGB,
                      width=line + 1 if travelled else line)
    (wrist_px,), _ = camera.project(wrist_m, width, height)
    if np.isfinite(wrist_px).all():
        r = 2 * line + 1
        draw.ellipse([*(wrist_px - r), *(wrist_px + r)], outline=MARK_RGB, width=max(1, line - 1))
    (big, big_h), (small, small_h) = _font(max(12, height // 16)), _font(max(10, height // 26))
    pad = max(4, height // 60)
    pace = "real time" if abs(speed - 1.0) < 1e-9 else f"{speed:g}x speed"
    _text(draw, (pad, pad), f"t = {t_s:.2f} s", big)
    _text(draw, (pad, pad + big_h + pad // 2), pace, small)
    tilt = f"tray tilt {tilt_deg:.0f}°"
    _text(draw, (width - pad - draw.textlength(tilt, font=small), pad), tilt, small)
    x, y = pad, height - pad - small_h
    for label, colour in (("wrist path: travelled", TRAVELLED_RGB), ("ahead", AHEAD_RGB)):
        draw.line([(x, y + small_h // 2 + 1), (x + 3 * small_h // 2, y + small_h // 2 + 1)], fill=colour,
                  width=line + 1)
        x += 3 * small_h // 2 + pad // 2
        _text(draw, (x, y), label, small)
        x += draw.textlength(label, font=small) + 2 * pad
    return np.asarray(image)


def write_gif(frames, times_s, out: str | Path, speed: float = 1.0, hold_s: float = 1.0) -> list[int]:
    """Write the frames as a looping GIF, atomically: frame i lasts (t_{i+1} - t_i) / speed, in
    whole centiseconds with the rounding carried over (so that the durations add up to the
    simulated time divided by ``speed``), the last one ``hold_s``. Returns the durations in ms."""
    import imageio.v3 as iio

    times = np.asarray(times_s, float)
    if len(frames) != len(times) or not len(times):
        raise ValueError(f"write_gif: {len(frames)} frames for {len(times)} times")
    ends = np.round((times - times[0]) / speed / GIF_FRAME_QUANTUM_S).astype(int)  # centiseconds since the start
    durations = [10 * int(c) for c in np.diff(ends)] + [10 * int(round(hold_s / GIF_FRAME_QUANTUM_S))]
    durations = [max(d, 10) for d in durations]
    with atomic_path(out) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=durations, loop=0)
    return durations


def make_plan_gif(plan, out: str | Path, config: GifConfig = GifConfig(), feedforward: str = "nominal",
                  identified_path: str | Path | None = None, progress: bool = False) -> list[int]:
    """``record_plan`` then ``write_gif``; returns the frame durations in ms."""
    frames, times = record_plan(plan, config, feedforward, identified_path, progress)
    return write_gif(frames, times, out, config.speed, config.hold_s)


def _unoccluded(px: np.ndarray, point_depth: np.ndarray, depth: np.ndarray, camera: Camera,
                tolerance_m: float = 0.03) -> np.ndarray:
    """(n,) bool: the projected point is inside the image and nothing in the depth buffer is more
    than ``tolerance_m`` in front of it."""
    height, width = depth.shape
    inside = np.isfinite(point_depth) & (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < height)
    shown = np.zeros(len(px), bool)
    idx = np.flatnonzero(inside)
    x, y = px[idx, 0].astype(int), px[idx, 1].astype(int)
    near, far = camera.near_m, camera.far_m
    linear = lambda d: far * near / (far - (far - near) * d)  # the depth buffer's scale to metres
    shown[idx] = linear(point_depth[idx]) <= linear(depth[y, x]) + tolerance_m
    return shown


def _font(size: int):
    """PIL's default font at ``size`` px and its line height (Pillow < 10.1: its fixed bitmap font)."""
    from PIL import ImageFont

    try:
        font = ImageFont.load_default(size=size)
    except TypeError:
        font = ImageFont.load_default()
    top, bottom = font.getbbox("Tg")[1::2]
    return font, int(bottom - min(top, 0))


def _text(draw, xy, text: str, font) -> None:
    """White text with a black outline: readable on the floor's checkers and on the arm."""
    draw.text(xy, text, fill=(255, 255, 255), font=font, stroke_width=2, stroke_fill=(0, 0, 0))
