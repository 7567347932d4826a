"""geohat-data: datasets, demo collection and training for GeoHAT."""

__version__ = "0.1.0"
