"""benchmarks/ball_in_cup_anatomy.py: the anatomy of an evaluation, on episodes whose figures are known by hand."""

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks import ball_in_cup_anatomy  # noqa: E402

ENV = SimpleNamespace(alpha=1000.0, dt=0.01, cup_radius=0.04, ball_radius=0.02)


def _episodes():
    """Four starts over 4 steps: 0 crosses 1 cm off the axis at step 1 and stays in from step 2; 1 crosses 1.5 cm
    off at step 2, is in at that step only, lost at the horizon; 2 crosses 3 cm off (a rim hit) and never goes in;
    3 never crosses. The ball's rim-frame centre falls by 5 cm per step (5 m/s) around the crossing."""
    n, t = 4, 4
    rim = torch.zeros(n, t, 3, dtype=torch.float64)
    rim[..., 2] = torch.tensor([0.1, 0.05, 0.0, -0.05], dtype=torch.float64)
    crossed = torch.zeros(n, t, 1, dtype=torch.bool)
    crossed[0, 1:], crossed[1, 2:], crossed[2, 1:] = True, True, True
    d = torch.tensor([0.01, 0.015, 0.03, math.inf], dtype=torch.float64)
    catch = torch.where(crossed[..., 0], torch.exp(-ENV.alpha * d[:, None] ** 2), torch.zeros(n, t, dtype=torch.float64))
    success = torch.zeros(n, t, 1, dtype=torch.bool)
    success[0, 2:], success[1, 2] = True, True
    nxt = TensorDict({"ball_rim": rim, "success": success, "crossed": crossed, "catch": catch[..., None]}, batch_size=[n, t])
    return TensorDict({"next": nxt}, batch_size=[n, t])


def test_anatomy_of_known_episodes():
    figures = ball_in_cup_anatomy.anatomy(_episodes(), ENV)
    assert figures["success_rate"] == 0.25  # start 0 only
    assert figures["entered"] == 0.5 and figures["kept"] == 0.5  # starts 0 and 1 went in; 0 stayed
    assert figures["clean"] == 0.5 and figures["clean_kept"] == 0.5  # 1 and 1.5 cm are within the 2 cm clearance
    assert figures["entry_speed"] == pytest.approx(5.0, rel=1e-12)  # 5 cm per 10 ms step, starts 0 and 1
    assert figures["steps_in_lost"] == 1.0  # start 1 was in for one step


def test_reruns_must_reproduce_the_committed_figures():
    same = ball_in_cup_anatomy._same
    assert same(0.18000000715255737, 0.18)  # a float32 success rate of an older result file
    assert not same(0.18, 0.2) and same(None, None) and not same(40, 60)
