"""TPS-Drive: Think in Purified Space — reference implementation."""

__version__ = "0.1.0"
