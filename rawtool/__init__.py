"""rawtool: noisy camera raw bursts to high-dynamic-range 3D scenes (RawNeRF)."""

__version__ = "0.1.0"
