"""Waiting on a condition with a generous deadline, never a fixed sleep."""
import time


def waited(condition, timeout_s: float) -> bool:
    """Whether `condition()` held within `timeout_s` (returns as soon as it does)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return bool(condition())


def wait_until(condition, timeout_s: float = 60.0) -> None:
    """Return as soon as `condition()` holds; fail the test after `timeout_s`."""
    assert waited(condition, timeout_s), 'condition not met in time'
