"""Target versus measured stage motion (the paper's Fig. 4), with tracking statistics.

For every joint: the commanded angle (held until the next command) against the
measured angle, the RMS and largest tracking error, the lag of the measured
angle behind the command (the delay that best aligns the two, refined to below
the grid step), the largest speed, and the time spent outside the joint's
limits.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Mapping, Optional

import numpy as np

from .errors import MocapError
from .recording import JointSeries, natural_key

__all__ = ["JointTracking", "joint_tracking", "estimate_lag_s", "held", "format_table", "write_tracking",
           "write_tracking_json", "write_tracking_csv", "DEFAULT_LIMITS_RAD"]

#: The paper's joint ranges, radians, by the ending of a joint's name.
DEFAULT_LIMITS_RAD = {"pan": (-math.pi / 2, math.pi / 2), "tilt": (-math.pi / 4, math.pi / 4)}


@dataclass(frozen=True)
class JointTracking:
    """How well one joint followed its commands.

    Attributes
    ----------
    joint : str
        The joint's name.
    n_samples : int
        Measured samples.
    rms_error_deg, max_error_deg : float
        RMS and largest difference between the measured angle and the command in
        force, degrees.
    lag_ms : float
        How long the measured angle trails the command (:func:`estimate_lag_s`),
        milliseconds; NaN when the command does not move.
    max_speed_deg_s : float
        Largest speed over about 5 ms, degrees per second.
    time_outside_s : float
        Time spent outside the joint's limits, seconds.
    """

    joint: str
    n_samples: int
    rms_error_deg: float
    max_error_deg: float
    lag_ms: float
    max_speed_deg_s: float
    time_outside_s: float

    def to_dict(self) -> dict:
        """The fields by name, in order (a row of the statistics files)."""
        return asdict(self)


def held(command: JointSeries, t_ns: np.ndarray) -> np.ndarray:
    """The command in force at each time (the last one sent before it; the first before any).

    Parameters
    ----------
    command : JointSeries
        The commands of one joint (at least one).
    t_ns : ndarray of int64, shape (n,)
        Times, nanoseconds of the stamps' clock.

    Returns
    -------
    ndarray of float64, shape (n,)
    """
    i = np.searchsorted(command.t_ns, t_ns, side="right") - 1
    return command.position[np.clip(i, 0, len(command.position) - 1)]


def estimate_lag_s(command: JointSeries, measured: JointSeries, max_lag_s: float = 0.3,
                   step_s: float = 0.001) -> float:
    """How long the measured angle trails the command: the delay ``tau`` that
    minimises the mean squared difference between ``measured(t)`` and
    ``command(t - tau)`` (the command interpolated linearly), over a grid of
    ``step_s``, refined by a parabola through the minimum.

    Parameters
    ----------
    command, measured : JointSeries
        The commands and the measured angles of one joint.
    max_lag_s, step_s : float
        The largest delay tried and the grid step, seconds.

    Returns
    -------
    float
        The delay, seconds; NaN when the command does not move or the series
        overlap too little.
    """
    if len(command.t_ns) < 2 or len(measured.t_ns) < 4 or np.ptp(command.position) == 0:
        return float("nan")
    t_c = (command.t_ns - measured.t_ns[0]) / 1e9
    t_m = (measured.t_ns - measured.t_ns[0]) / 1e9
    lags = np.arange(0.0, max_lag_s + step_s / 2, step_s)
    inside = (t_m - max_lag_s >= t_c[0]) & (t_m <= t_c[-1])
    if inside.sum() < 4:
        return float("nan")
    t = t_m[inside]
    y = measured.position[inside]
    cost = np.array([np.mean((y - np.interp(t - lag, t_c, command.position)) ** 2) for lag in lags])
    k = int(np.argmin(cost))
    shift = 0.0
    if 0 < k < len(lags) - 1:
        y0, y1, y2 = cost[k - 1], cost[k], cost[k + 1]
        denom = y0 - 2 * y1 + y2
        if denom > 0:
            shift = 0.5 * (y0 - y2) / denom
    return float((k + shift) * step_s)


def joint_tracking(states: Mapping[str, JointSeries], commands: Mapping[str, JointSeries],
                   limits: Optional[Mapping[str, tuple[float, float]]] = None) -> list[JointTracking]:
    """Tracking statistics of every joint that is both commanded and measured.

    Parameters
    ----------
    states, commands : mapping of joint name to JointSeries
        From :meth:`Recording.joint_states` and :meth:`Recording.joint_commands`.
    limits : mapping of joint name to (low, high) radians, optional
        Default: the paper's ranges, pan +-90 deg and tilt +-45 deg, by the
        joint name's ending.

    Returns
    -------
    list of JointTracking
        Sorted by joint name.

    Raises
    ------
    MocapError
        If no joint is both commanded and measured.
    """
    names = sorted((n for n in set(states) & set(commands) if len(states[n].t_ns) and len(commands[n].t_ns)),
                   key=natural_key)
    if not names:
        raise MocapError("no joint is both commanded and measured in the recording "
                         f"(measured: {', '.join(sorted(states)) or 'none'}; "
                         f"commanded: {', '.join(sorted(commands)) or 'none'})")
    out = []
    for name in names:
        s, c = states[name], commands[name]
        target = held(c, s.t_ns)
        error = s.position - target
        dt = np.diff(s.t_ns) / 1e9
        window = max(1, int(round(0.005 / np.median(dt)))) if len(dt) else 1
        speed = (np.abs(s.position[window:] - s.position[:-window]) / ((s.t_ns[window:] - s.t_ns[:-window]) / 1e9)
                 if len(s.t_ns) > window else np.zeros(1))
        low, high = (limits or {}).get(name) or DEFAULT_LIMITS_RAD.get(name.rsplit("_", 1)[-1], (-math.inf, math.inf))
        outside = (s.position[:-1] < low) | (s.position[:-1] > high)
        out.append(JointTracking(
            joint=name,
            n_samples=len(s.t_ns),
            rms_error_deg=math.degrees(float(np.sqrt(np.mean(error ** 2)))),
            max_error_deg=math.degrees(float(np.max(np.abs(error)))),
            lag_ms=1000.0 * estimate_lag_s(c, s),
            max_speed_deg_s=math.degrees(float(np.max(speed))),
            time_outside_s=float(np.sum(dt[outside])) if len(dt) else 0.0,
        ))
    return out


def format_table(rows: list[JointTracking]) -> str:
    """The statistics as the table ``mocap motors`` prints, a line per joint under a header."""
    head = (f"{'joint':<14} {'rms err deg':>11} {'max err deg':>11} {'lag ms':>7} {'max speed deg/s':>15} "
            f"{'outside s':>9}")
    lines = [head]
    for r in rows:
        lines.append(f"{r.joint:<14} {r.rms_error_deg:11.3f} {r.max_error_deg:11.3f} {r.lag_ms:7.1f} "
                     f"{r.max_speed_deg_s:15.1f} {r.time_outside_s:9.3f}")
    return "\n".join(lines)


def write_tracking(rows: list[JointTracking], stem) -> list[str]:
    """Write the statistics as ``{stem}.json`` and ``{stem}.csv``, each whole or not at all.

    Parameters
    ----------
    rows : list of JointTracking
        At least one.
    stem : str or Path
        The two files' path without their suffix.

    Returns
    -------
    list of str
        The two paths.
    """
    paths = [f"{stem}.json", f"{stem}.csv"]
    write_tracking_json(rows, paths[0])
    write_tracking_csv(rows, paths[1])
    return paths


def write_tracking_json(rows: list[JointTracking], path) -> None:
    """Write the statistics to ``path`` as a JSON list of objects (:meth:`JointTracking.to_dict`), atomically.

    Parameters
    ----------
    rows : list of JointTracking
        One object each, in this order.
    path : str or os.PathLike
        The JSON file written; replaced whole, or left as it was on an error.

    Raises
    ------
    OutputError
        If ``path`` cannot be written.
    """
    import json

    from .files import atomic_write

    with atomic_write(path) as stream:
        json.dump([r.to_dict() for r in rows], stream, indent=2)


def write_tracking_csv(rows: list[JointTracking], path) -> None:
    """Write the statistics to ``path`` as CSV, a row per joint (at least one), atomically.

    Parameters
    ----------
    rows : list of JointTracking
        One row each, in this order; the first one's :meth:`JointTracking.to_dict` keys make
        the header.
    path : str or os.PathLike
        The CSV file written; replaced whole, or left as it was on an error.

    Raises
    ------
    IndexError
        If ``rows`` is empty (``path`` is then left as it was).
    OutputError
        If ``path`` cannot be written.
    """
    from .files import atomic_write

    with atomic_write(path) as stream:
        keys = list(rows[0].to_dict())
        stream.write(",".join(keys) + "\n")
        for r in rows:
            stream.write(",".join(str(v) for v in r.to_dict().values()) + "\n")
