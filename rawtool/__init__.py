"""rawtool: noisy camera raw bursts to high-dynamic-range 3D scenes (RawNeRF)."""

import os

# Image passes run as many short OpenMP regions; spinning threads waiting between them
# slow a busy machine (parallel batch jobs) by 10× or more. Set before torch loads OpenMP;
# a value the user exported wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
