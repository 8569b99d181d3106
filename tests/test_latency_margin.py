"""The latency-margin experiment (sim_bus.experiments.latency_margin) tells a stable hold from
an oscillating one, on the daemon's loop in simulated time."""

from __future__ import annotations

import pytest

from sim_bus.experiments.latency_margin import hold_at_latency, main

# Short holds: 3 s windows. Measured on the PCC plant (16 s holds, 25 g at 4 s): no saturation
# up to 14 ms, 13 % of the cycles saturated at 16 ms, 32 % at 24 ms (docs/control.md).
HOLD_S, WINDOW_S = 9.0, 3.0


@pytest.fixture(scope="module")
def usual() -> dict:
    """The hold at the mocap's usual latency (8 ms), run once for the module."""
    return hold_at_latency(0.008, hold_s=HOLD_S, change_after_s=WINDOW_S)


def test_a_hold_at_the_mocaps_usual_latency_is_stable_and_recovers_from_the_payload(
        usual: dict) -> None:
    row = usual
    assert not row["oscillating"], row
    assert row["end_state"] == "ARMED" and row["faults"] == [], row
    # the payload disturbs the hold, and the AC takes it back out
    assert row["after_change"]["max_cm"] > 2 * row["before"]["max_cm"], row
    assert row["last"]["mean_cm"] < 1.5 * row["before"]["mean_cm"] + 0.05, row


def test_three_times_that_latency_makes_the_hold_oscillate(usual: dict) -> None:
    row = hold_at_latency(0.030, hold_s=HOLD_S, change_after_s=WINDOW_S)
    assert row["oscillating"], row
    assert row["last"]["mean_cm"] > 3 * usual["last"]["mean_cm"], row


@pytest.mark.parametrize("kwargs, match", [
    ({"latency_s": -0.001}, "latency_s"),
    ({"latency_s": 0.008, "hold_s": 5.0, "change_after_s": 2.0}, "three windows"),
])
def test_bad_arguments_are_refused_with_what_was_wrong(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        hold_at_latency(**kwargs)


def test_the_command_line_refuses_a_latency_that_is_not_a_number(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--latency-ms", "8,abc"])
    assert exc.value.code == 2
    assert "--latency-ms" in capsys.readouterr().err
