"""File formats by suffix, shared by the config checks and the readers; imports no reader."""

USD_SUFFIXES = frozenset({".usd", ".usda", ".usdc", ".usdz"})

__all__ = ["USD_SUFFIXES"]
