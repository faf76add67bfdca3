"""The two-stage baseline: robust triangulation, filtering, scaling, per-frame inverse kinematics."""
