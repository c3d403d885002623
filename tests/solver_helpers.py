"""Helpers for the tests that hold the solvers to OSQP."""

import contextlib
import os


@contextlib.contextmanager
def quiet_stdout():
    """OSQP's C code prints 'Polishing not needed' to fd 1 whatever its verbosity."""
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)
