"""The zarr store: layout, crash-safe writing, reading, statistics, validation and inspection."""

import warnings

# The layout uses numcodecs filters (delta, fixed-scale): registered zarr-python extensions that
# any zarr-python with numcodecs reads, though not in the v3 core spec, which zarr warns about.
warnings.filterwarnings("ignore", message="Numcodecs codecs are not in the Zarr version 3")
