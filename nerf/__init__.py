"""The NeRF backend: torch only, never imports rawtool. It takes rays, targets, masks and exposures."""
