"""The tests' one bounded wait: poll a predicate until it is truthy or time runs out."""
import time


def wait_until(predicate, timeout, what, every=0.1):
    """The predicate's first truthy value; AssertionError naming `what` after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out waiting for {what}")
