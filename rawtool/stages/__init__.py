"""One module per stage, each with a `run(scene, ...)` that returns its manifest."""
