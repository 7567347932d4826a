# geohat_v1 with a checksum on every chunk (zarr v3's standard crc32c codec, 4 bytes a chunk):
# a chunk whose bytes changed on disk fails to read, naming the array and chunk, instead of
# decoding to altered pixels. Cost measured by bench/bench_storage.py (README "Storage layout").
name: geohat_v2
base: geohat_v1
checksum: crc32c
