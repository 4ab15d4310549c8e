"""What the emulated sensors measure: the simulator's series, played back on the host clock."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Playback:
    """A scenario's series and its capture instants (scenario µs) for a SeriesSource."""

    series: dict[str, np.ndarray]
    capture_time_us: np.ndarray


class SeriesSource:
    """Values of a series at host time ``t_us``, replayed from ``start_us``.

    With a scenario and ``capture_period_s``, capture k of the scenario is played in the slot
    ``[start + k·period, start + (k+1)·period)`` (scenario time = capture k's first frame plus
    the time into the slot), so that an acquisition bursting once per period sees the tilt or
    LVDT of the capture the emulated camera shows; captures cycle. Without a period the
    scenario is played at 1× from its start. Without a scenario it is a smooth non-repeating
    test signal (sinusoids of incommensurate periods) so every value can be matched to truth.
    """

    def __init__(self, playback: Playback | None, start_us: int, fallback: str,
                 capture_period_s: float | None = None):
        self.start_us = int(start_us)
        self.fallback = fallback
        self.playback = playback
        self.capture_period_s = capture_period_s
        if playback is not None:
            time_us = np.asarray(playback.series["time_us"], dtype=np.int64)
            self.t0_us = int(time_us[0])
            self.t_rel_s = (time_us - self.t0_us) / 1e6
            self.values = {k: np.asarray(v, dtype=float)
                           for k, v in playback.series.items() if k != "time_us"}
            self.capture_rel_s = (np.asarray(playback.capture_time_us) - self.t0_us) / 1e6

    def scenario_s(self, t_us: int) -> float:
        """Scenario time (s from the series' start) played at host time ``t_us``."""
        elapsed_s = (t_us - self.start_us) / 1e6
        if self.capture_period_s:
            k, into_s = divmod(max(elapsed_s, 0.0), self.capture_period_s)
            return float(self.capture_rel_s[int(k) % len(self.capture_rel_s)] + into_s)
        return elapsed_s % max(float(self.t_rel_s[-1]), 1e-6)

    def at(self, t_us: int) -> dict[str, float]:
        """The measured values at host time ``t_us``."""
        if self.playback is not None:
            s = self.scenario_s(t_us)
            return {k: float(np.interp(s, self.t_rel_s, v)) for k, v in self.values.items()}
        t_s = (t_us - self.start_us) / 1e6
        if self.fallback == "tilt":
            return {
                "tilt_x_deg": 0.5 * math.sin(2 * math.pi * t_s / 7.3) + 0.01 * t_s,
                "tilt_y_deg": -0.3 * math.cos(2 * math.pi * t_s / 5.1) + 0.2,
                "temperature_c": 20.0 + 2.0 * math.sin(2 * math.pi * t_s / 61.0),
            }
        return {"displacement_mm": 25.0 + 10.0 * math.sin(2 * math.pi * t_s / 9.7) + 0.05 * t_s}


def scenario_playback(name: str | None, kind: str, seed: int = 0,
                      noise: str = "default") -> Playback | None:
    """The simulator's ``tilt_series()`` / ``lvdt_series()`` of scenario ``name`` (None: none)."""
    if not name:
        return None
    from pipeline.simulation import make_scenario

    scenario = make_scenario(name, seed=seed, noise=noise)
    series = scenario.tilt_series() if kind == "tilt" else scenario.lvdt_series()
    return Playback(series, np.asarray(scenario.frame_time_us)[:, 0])


def add_playback_args(parser) -> None:
    """The scenario-playback options every series emulator's command line shares."""
    parser.add_argument("--scenario", help="pipeline.simulation._scenarios name to play (default: test signal)")
    parser.add_argument("--capture-period", type=float, metavar="S",
                        help="play scenario capture k in [start + k·S, start + (k+1)·S)")
    parser.add_argument("--start-us", type=int, help="host µs the playback starts (default: now)")
    parser.add_argument("--noise", default="default", help="simulator noise profile")
    parser.add_argument("--seed", type=int, default=0)
