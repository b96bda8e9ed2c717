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
    MeshConfig,
    ModuliConfig,
    MonitorConfig,
    PinConfig,
    PinMotion,
    PlasticityConfig,
    ShotConfig,
    SpringsConfig,
    SpringSet,
    WindConfig,
)

__all__ = [
    "Box", "ConfigError", "ContinuumConfig", "FrameRange", "GarmentConfig", "GridConfig",
    "IntegratorConfig", "MaterialConfig", "MeshConfig", "ModuliConfig", "MonitorConfig",
    "PinConfig", "PinMotion", "PlasticityConfig", "ShotConfig", "SpringSet", "SpringsConfig",
    "WindConfig", "config_hash", "config_schema", "dump_config", "load_config",
]
