"""The paper's evaluation: drive laps without the supervisor and measure them.

The car starts at the start pose and drives `laps` consecutive laps; a collision (or a
lap that takes longer than 3 x the nominal lap time) fails that lap and puts the car
back at the start.  Metrics (docs/design.md §4):

- success_rate: laps completed without collision / laps attempted (0..1)
- mean_lap_time_s over completed laps, and normalised_lap_time = it / (centerline length / speed)
- mean_abs_steering_rad: mean |steering command| over every step driven
- total_curvature: sum of |kappa| along the 10 Hz path of a completed lap (1/m), averaged
  over completed laps, kappa = heading change / distance between path points
- distance_m: metres driven in all
- speed_m_s: the fixed speed driven; for a racing driver, which picks its own, None (and
  normalised_lap_time too): mean_speed_m_s says how fast it went
- with a supervisor: interventions_per_lap
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from shared.policy import NumpyPolicy, load_policy
from shared.track import Track
from vehicle.platform import Sensors
from vehicle.pure_pursuit import PurePursuit
from vehicle.sim import SimCar, SimConfig
from vehicle.sim.platform import SimPlatform

Driver = Callable[[Sensors], "float | np.ndarray"]     # steering (rad), or (steering, speed)


def policy_driver(policy: NumpyPolicy) -> Driver:
    """The deterministic policy on its observation (no exploration noise); a racing
    policy drives its own speed."""
    return lambda sensors: policy.act(policy.observation(sensors))


def pure_pursuit_driver(track: Track) -> Driver:
    pp = PurePursuit(track)
    return lambda sensors: pp.steer(*sensors.pose)


@dataclass
class LapRecord:
    completed: bool
    time_s: float | None
    path: np.ndarray            # (n, 2) true positions at 10 Hz, from the lap's start
    steering: np.ndarray        # commands driven during the lap
    speed: np.ndarray           # m/s after each step of the lap
    interventions: int
    end: str                    # "lap", "collision" or "timeout"


@dataclass
class Evaluation:
    summary: dict
    laps: list[LapRecord] = field(repr=False)


def path_curvature(path: np.ndarray) -> np.ndarray:
    """|kappa| at each interior point of a polyline: turn angle / mean adjacent segment length."""
    seg = np.diff(path, axis=0)
    ds = np.hypot(seg[:, 0], seg[:, 1])
    keep = ds > 1e-9
    seg, ds = seg[keep], ds[keep]
    if len(seg) < 2:
        return np.zeros(0)
    heading = np.arctan2(seg[:, 1], seg[:, 0])
    turn = (np.diff(heading) + math.pi) % (2 * math.pi) - math.pi
    return np.abs(turn) / (0.5 * (ds[1:] + ds[:-1]))


def evaluate(track: Track, driver: Driver, laps: int = 20, supervisor=None, speed: float = 2.0,
             seed: int = 0, on_lap: Callable[[LapRecord], None] | None = None) -> Evaluation:
    """Drive `laps` laps with `driver` (optionally under `supervisor`) and measure them."""
    if laps <= 0:
        raise ValueError("laps must be > 0")
    config = SimConfig(speed=speed)
    platform = SimPlatform(SimCar(track, config), seed=seed)
    nominal = track.length / config.speed
    max_steps = int(math.ceil(3.0 * nominal / config.agent_dt))
    records: list[LapRecord] = []
    reset_supervisor = getattr(supervisor, "reset", lambda: None)
    reset_supervisor()
    racing = False
    while len(records) < laps:
        path, steering, interventions, speeds = [platform.car.true_pose()[:2]], [], 0, []
        end = None
        while end is None:
            sensors = platform.sensors()
            wanted = driver(sensors)
            racing = np.ndim(wanted) > 0          # (steering, speed): a racing driver picks its own speed
            action, speed = (float(wanted[0]), float(wanted[1])) if racing else (float(wanted), config.speed)
            if supervisor is not None:
                d = supervisor.check(pose=sensors.pose, speed=sensors.speed, steering=sensors.steering,
                                     action=wanted if racing else action, yaw_rate=sensors.yaw_rate)
                action, speed = float(d.action), float(d.speed) if racing else speed
                interventions += bool(d.intervened)
            platform.drive(action, speed)
            info = platform.sensors().info
            speeds.append(info["speed"])
            path.append(info["true_pose"][:2])
            steering.append(action)
            if info["collision"]:
                end = "collision"
            elif info["lap_completed"]:
                end = "lap"
            elif len(steering) >= max_steps:
                end = "timeout"
        done = end == "lap"
        rec = LapRecord(done, info["lap_time_s"] if done else None, np.asarray(path), np.asarray(steering),
                        np.asarray(speeds), interventions, end)
        records.append(rec)
        if on_lap is not None:
            on_lap(rec)
        if not done:
            platform.reset()
            reset_supervisor()

    done = [r for r in records if r.completed]
    mean_time = float(np.mean([r.time_s for r in done])) if done else None
    summary = {
        "map": track.name, "laps": len(records), "laps_completed": len(done),
        "collisions": sum(r.end == "collision" for r in records), "timeouts": sum(r.end == "timeout" for r in records),
        "success_rate": len(done) / len(records),
        "mean_lap_time_s": round(mean_time, 3) if mean_time is not None else None,
        "normalised_lap_time": round(mean_time / nominal, 4) if mean_time is not None and not racing else None,
        "mean_abs_steering_rad": round(float(np.abs(np.concatenate([r.steering for r in records])).mean()), 5),
        "total_curvature": (round(float(np.mean([path_curvature(r.path).sum() for r in done])), 3)
                            if done else None),
        "distance_m": round(sum(float(np.hypot(*np.diff(r.path, axis=0).T).sum()) for r in records), 2),
        "steps": sum(len(r.steering) for r in records), "speed_m_s": None if racing else config.speed,
        "mean_speed_m_s": round(float(np.concatenate([r.speed for r in records]).mean()), 3),
        "centerline_m": round(track.length, 3), "lap_times_s": [round(r.time_s, 2) for r in done],
    }
    if supervisor is not None:
        summary["interventions"] = sum(r.interventions for r in records)
        summary["interventions_per_lap"] = round(summary["interventions"] / len(records), 3)
    return Evaluation(summary, records)


def evaluate_run(track: Track, run_dir, config, on_lap: Callable[[LapRecord], None] | None = None) -> dict:
    """A training run's policy (`run_dir`'s policy.npz) driven `config.eval_laps` laps
    (a TrainConfig's) without the supervisor, at the run's speed and seed: the summary."""
    return evaluate(track, policy_driver(NumpyPolicy(load_policy(run_dir))), laps=config.eval_laps,
                    speed=config.actor.speed, seed=config.seed, on_lap=on_lap).summary


def plot_paths(track: Track, evaluation: Evaluation, path: str) -> None:
    """The driven paths over the track (the paper's Fig. 10): walls dark, centerline
    dashed, each lap a line coloured from the first lap to the last, failed laps ending
    in a red cross; a legend says which is which."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from shared.atomic import write_atomic

    rows, cols = track.free.shape
    ox, oy, _ = track.origin
    extent = (ox, ox + cols * track.resolution, oy, oy + rows * track.resolution)
    fig, ax = plt.subplots(figsize=(8, 8 * rows / max(cols, 1) + 0.6))
    walls = plt.get_cmap("Greys")
    ax.imshow(~track.free, origin="lower", extent=extent, cmap=walls, vmin=0, vmax=1.6, interpolation="nearest")
    c = np.vstack([track.centerline, track.centerline[:1]])
    ax.plot(c[:, 0], c[:, 1], "--", color="0.6", lw=0.8)
    cmap = plt.get_cmap("viridis")
    n = len(evaluation.laps)
    for i, rec in enumerate(evaluation.laps):
        ax.plot(rec.path[:, 0], rec.path[:, 1], color=cmap(i / max(n - 1, 1)), lw=0.9, alpha=0.8)
        if not rec.completed:
            ax.plot(rec.path[-1, 0], rec.path[-1, 1], "x", color="red", ms=9, mew=2)
    s = evaluation.summary
    laps = f"mean lap {s['mean_lap_time_s']} s" if s["laps_completed"] else "no lap completed"
    ax.set_title(f"{track.name}: {s['laps_completed']}/{s['laps']} laps, {laps}")
    handles = [Patch(facecolor=walls(1 / 1.6), label="wall"), Line2D([], [], ls="--", color="0.6", label="centerline"),
               Line2D([], [], color=cmap(0.0), label="lap 1")]
    if n > 1:
        handles.append(Line2D([], [], color=cmap(1.0), label=f"lap {n} (colour: lap order)"))
    if s["laps_completed"] < n:
        handles.append(Line2D([], [], ls="", marker="x", color="red", ms=9, mew=2,
                              label="collision or timeout (the lap restarts)"))
    ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.85)
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", xlim=(c[:, 0].min() - 2, c[:, 0].max() + 2),
           ylim=(c[:, 1].min() - 2, c[:, 1].max() + 2))
    fig.tight_layout()
    try:
        write_atomic(path, lambda f: fig.savefig(f, format="png", dpi=120))
    finally:
        plt.close(fig)
