"""ndst-app: Neural Driving Style Transfer as an interactive app."""

import os as _os

# Set before anything imports torch, whose OpenMP runtime reads it once at load. By default
# an OpenMP thread that finishes its share spins on its core; on a 2-core machine shared with
# other jobs that spinning held the core its partner thread was waiting for, and a 2-thread
# personalize ran 2-5x slower (docs/results.md, "Benchmarks"). Sleeping threads give identical
# results. An explicit OMP_WAIT_POLICY in the environment wins.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
