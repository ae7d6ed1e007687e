"""The package version: the one place pyproject.toml and the run marker read it from."""

__version__ = "0.1.0"
