"""Where the controller meets the autopilot (onboard.control.execution): the observer makes an open-loop autopilot
execute the certified acceleration; the stage predicts over the response lag."""

from __future__ import annotations

import math

import pytest

from onboard.control.execution import Execution, ExecutionObserver, ExecutionParams, ObserverParams
from onboard.mission.circle import execution_params
from skybid.flavors import Flavor

W_RAD_S = 2.0 * math.pi / 20.0


def certified(t_s: float) -> tuple[float, float, float]:
    """S1's centripetal acceleration (5 m, 20 s): what the CLBF asks for on the circle."""
    return (-5.0 * W_RAD_S**2 * math.cos(W_RAD_S * t_s), -5.0 * W_RAD_S**2 * math.sin(W_RAD_S * t_s), 0.0)


def fly(obs: ExecutionObserver, drag_1_s: float, lag_s: float, duration_s: float, dt_s: float = 0.01
        ) -> list[float]:
    """A vehicle that executes the sent acceleration through a first-order lag minus linear drag; returns the
    horizontal gap between executed and certified acceleration at every step."""
    vel = [-0.0, 5.0 * W_RAD_S, 0.0]
    acc = [0.0, 0.0, 0.0]
    gaps = []
    for k in range(round(duration_s / dt_s)):
        t = k * dt_s
        want = certified(t)
        sent = obs.command(t, (vel[0], vel[1], vel[2]), want)
        for i in range(2):
            acc[i] += (1.0 - math.exp(-dt_s / lag_s)) * (sent[i] - acc[i])
            executed = acc[i] - drag_1_s * vel[i]
            vel[i] += executed * dt_s
        gaps.append(math.hypot(acc[0] - drag_1_s * vel[0] - want[0], acc[1] - drag_1_s * vel[1] - want[1]))
    return gaps


def test_drag_is_observed_and_cancelled() -> None:
    # PX4 SIH-like: 0.3 m/s² of drag per m/s (SIH_KDV 0.2 N s/m on 0.65 kg), 0.1 s of response lag.
    without = fly(ExecutionObserver(ObserverParams(enabled=False)), 0.3, 0.1, 20.0)
    with_obs = fly(ExecutionObserver(), 0.3, 0.1, 20.0)
    assert max(without[-500:]) > 0.3  # the drag (the uncontrolled vehicle slows, so less than 0.47 m/s²)
    # What is left: d turns with the circle and is followed through τ = 0.5 s (|d|·ω·τ ≈ 0.05 m/s²).
    assert max(with_obs[-500:]) < 0.3 * max(without[-500:])


def test_an_autopilot_that_executes_exactly_is_left_alone() -> None:
    obs = ExecutionObserver(ObserverParams(lag_s=0.1))
    gaps = fly(obs, 0.0, 0.1, 10.0)
    assert max(gaps[-500:]) < 0.02 and math.hypot(*obs.estimate_m_s2) < 0.01


def test_the_estimate_is_bounded() -> None:
    obs = ExecutionObserver(ObserverParams(max_m_s2=0.2))
    fly(obs, 2.0, 0.1, 10.0)  # a huge drag: the observer may cancel only 0.2 m/s² of it
    assert math.hypot(*obs.estimate_m_s2) == pytest.approx(0.2)


def test_a_gap_restarts_the_measurement() -> None:
    obs = ExecutionObserver()
    obs.command(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    obs.command(5.0, (9.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # 5 s later (a new sortie): not a 1.8 m/s² surprise
    assert obs.estimate_m_s2 == (0.0, 0.0)


def test_vertical_and_disabled_pass_through() -> None:
    obs = ExecutionObserver()
    fly(obs, 0.3, 0.1, 5.0)
    assert obs.command(5.0, (0.0, 0.0, 0.0), (0.0, 0.0, 1.25))[2] == 1.25
    off = ExecutionObserver(ObserverParams(enabled=False))
    assert off.command(0.0, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0)) == (4.0, 5.0, 6.0)


def test_only_an_open_loop_autopilot_gets_the_observer() -> None:
    assert execution_params(Flavor.PX4).observer.enabled
    assert not execution_params(Flavor.ARDUPILOT).observer.enabled  # its own loop already stabilises
    assert not execution_params(None).observer.enabled
    assert execution_params(Flavor.ARDUPILOT).response_lag_s == 0.1
    assert execution_params(Flavor.ARDUPILOT, 0.04).response_lag_s == 0.04  # skybid's vehicles, as launched
    assert execution_params(None).response_lag_s == 0.0


def test_the_stage_controls_the_state_predicted_over_the_response_lag() -> None:
    stage = Execution(ExecutionParams(response_lag_s=0.1))
    pos, vel, p, v, t = stage.state(1.0, (0.0, 0.0, 10.0), (1.0, 0.0, 0.0))
    assert (p, v, t) == (pos, vel, 1.0)  # nothing commanded yet: the sample as it is
    assert stage.command(1.0, vel, (2.0, 0.0, 0.0)) == (2.0, 0.0, 0.0)  # no observer: sent as certified
    pos, vel, p, v, t = stage.state(1.01, (0.01, 0.0, 10.0), (1.02, 0.0, 0.0))
    assert pos == (0.01, 0.0, 10.0) and t == pytest.approx(1.11)
    assert p[0] == pytest.approx(0.01 + 0.1 * vel[0] + 0.5 * 2.0 * 0.01) and v[0] == pytest.approx(vel[0] + 0.2)
    with pytest.raises(ValueError):
        ExecutionParams(response_lag_s=-0.1)


@pytest.mark.parametrize("bad", [{"time_constant_s": 0.0}, {"lag_s": -0.1}, {"max_gap_s": 0.0}])
def test_bad_parameters_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        ObserverParams(**bad)
