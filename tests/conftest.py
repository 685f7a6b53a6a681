"""Test-session settings.

The tracker's compiled kernels (``torchtrack.core.kernels``) cost each new Python process some seconds of
tracing, and the suite starts many (the CLI, the hypothesis workers): the suite runs them eagerly, and
``tests/test_kernels.py`` checks the compiled kernels against the eager ones. ``TORCHTRACK_COMPILE=1 make test``
runs the whole suite compiled.
"""

import os

os.environ.setdefault("TORCHTRACK_COMPILE", "0")
