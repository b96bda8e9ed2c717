"""Muslin's pipeline: shot configs, scene building, the runner, exporters and the CLI."""

__version__ = "0.1.0"
