"""The shot config: YAML in, frozen typed objects out (``load_config``)."""

from pipeline.config.errors import ConfigError
from pipeline.config.loader import config_hash, config_schema, dump_config, load_config
from pipeline.config.schema import (
    Box,
    ContinuumConfig,
    FrameRange,
    GarmentConfig,
    GridConfig,
    IntegratorConfig,
    MaterialConfig,
    MaterialMaps,
    MeshConfig,
    ModuliConfig,
    MonitorConfig,
    PatternConfig,
    PinConfig,
    PinMotion,
    PlasticityConfig,
    SeamConfig,
    SewingConfig,
    ShotConfig,
    SpringsConfig,
    SpringSet,
    VertexSelector,
    WindConfig,
)

__all__ = [
    "Box", "ConfigError", "ContinuumConfig", "FrameRange", "GarmentConfig", "GridConfig",
    "IntegratorConfig", "MaterialConfig", "MaterialMaps", "MeshConfig", "ModuliConfig",
    "MonitorConfig", "PatternConfig", "PinConfig", "PinMotion", "PlasticityConfig",
    "SeamConfig", "SewingConfig", "ShotConfig", "SpringSet", "SpringsConfig",
    "VertexSelector", "WindConfig", "config_hash", "config_schema", "dump_config", "load_config",
]
