"""Waiting on a condition with a generous deadline, never a fixed sleep."""
import time


def wait_until(condition, timeout_s: float = 60.0) -> None:
    """Return as soon as `condition()` holds; fail the test after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, 'condition not met in time'
        time.sleep(0.01)
