"""Seeing results: Meshcat scenes of posed models, markers, rays and cameras
(:mod:`drakehand.viz.meshcat_scene`), and reprojected models drawn on camera videos
(:mod:`drakehand.viz.overlay`)."""
