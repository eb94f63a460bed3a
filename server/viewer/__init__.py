"""The viser adapter: the only code that imports viser (`tests/test_layers.py` holds it to
that). `scene.SceneView` draws a `session.loop.SimulationLoop`'s snapshots and turns the
GUI's callbacks into its commands; `plots` is its plots' panel, `timeline` its timeline."""
