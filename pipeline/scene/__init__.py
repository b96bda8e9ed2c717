"""Scene building: a validated config becomes a frozen cloth model, its colliders and what
the exporters are told about it."""

from pipeline.scene.build import Scene, build_scene

__all__ = ["Scene", "build_scene"]
