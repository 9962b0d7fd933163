"""rawtool: noisy camera raw bursts to high-dynamic-range 3D scenes (RawNeRF)."""

import os

# Image passes run as many short OpenMP regions. With OpenMP's default spin-waiting, a
# second busy process on the machine (training, a parallel batch) stalls every region:
# a 12 MP tonemap then takes 5.8 s instead of 1.0 s on 2 cores. Sleeping threads avoid
# that. Set before torch loads OpenMP; a value the user exported wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
