"""The preemption watch: SIGTERM and SIGINT set the stop flag (one process), a second SIGINT stops
at once, and the previous handlers come back afterwards."""

import os
import signal

import pytest

from emma_jax.training import preemption


@pytest.mark.parametrize("number", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_asks_the_run_to_stop_after_the_current_step(number):
    before = signal.getsignal(number)
    with preemption.Watch() as watch:
        assert not watch.reached(1)
        os.kill(os.getpid(), number)
        assert watch.reached(2) and watch.signal_name == signal.Signals(number).name
    assert signal.getsignal(number) is before


def test_a_second_signal_stops_at_once():
    with preemption.Watch():
        os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
