"""Generate `tball_swing.npz`, the T-ball swing demonstration of arm7 (run: python mpskills/sim/data/make_tball_swing.py).

A smooth joint-space swing, the kind of movement a teacher shows by guiding the arm: the shoulder yaws
from -1.6 to 1.4 rad, sweeping the bat horizontally through the tee at yaw 0, while the shoulder pitch
lowers the arm from 1.50 to 1.80 rad, the elbow straightens from 0.3 to 0.05 rad and the wrist pitch
follows; every joint moves on the minimum-jerk profile `s(t) = 10 u^3 - 15 u^4 + 6 u^5`,
`u = (t - t0) / (t1 - t0)` clipped to [0, 1], between t0 = 0.1 s and t1 = 1.0 s of a 1.2 s episode
sampled at 10 ms. The bat passes the tee a few centimetres above the ball's centre: imitating it hits
the top of the ball (weakly, or not at all), and learning has to lower the swing at contact.
"""

from pathlib import Path

import numpy as np

DT, DURATION, T0, T1 = 0.01, 1.2, 0.1, 1.0
#                 yaw  pitch  roll elbow  roll  wrist  roll
START = np.array([-1.6, 1.50, 0.0, 0.30, 0.0, -0.10, 0.0])
END = np.array([1.4, 1.80, 0.0, 0.05, 0.0, 0.15, 0.0])


def minimum_jerk(t: np.ndarray) -> np.ndarray:
    u = np.clip((t - T0) / (T1 - T0), 0.0, 1.0)
    return 10 * u**3 - 15 * u**4 + 6 * u**5


def swing() -> np.ndarray:
    t = np.arange(round(DURATION / DT) + 1) * DT
    return START + minimum_jerk(t)[:, None] * (END - START)


if __name__ == "__main__":
    out = Path(__file__).with_name("tball_swing.npz")
    np.savez(out, q=swing(), dt=np.float64(DT))
    print(f"wrote {out}")
