# Import of a LeRobot v3.0 dataset into a store (schema: lerobot_map):
#   geohat-data import PATH --format lerobot -o STORE [--map FILE]
# These defaults fit datasets this project exported (`geohat-data export --format lerobot`),
# whose meta/geohat_export.json names the embodiment, the task and each episode's metadata.
# For any other dataset copy this file and name what it holds (see the README's Import section).

# Under pipelines/embodiments/, or a path; "auto": the one meta/geohat_export.json names.
embodiment: auto
# The store's task attribute; "auto": meta/geohat_export.json's, else the dataset folder's name.
task: auto

# "auto": observation.images.head and observation.images.wrist (RGB video), their depth maps
# observation.images.<cam>_depth, the intrinsics observation.intrinsics.<cam> and, where the
# dataset has them (export --pointmaps), observation.pointmap.<cam> / pointmap_valid.<cam>.
# Or per dataset camera (head, wrist):
#   head:
#     rgb: observation.images.cam_high
#     depth: observation.images.cam_high_depth      # a depth-map video (is_depth_map)
#     intrinsic_cv: [[387.0, 0, 64.0], [0, 387.0, 64.0], [0, 0, 1]]   # or intrinsics: FEATURE
cameras: auto

state: observation.state
action: action
# LeRobot per-dimension name -> embodiment name (state and action), where they differ.
rename: {}

# PointMaps from depth maps: valid where the depth code is > 0 and the depth in (0, max_depth_m].
max_depth_m: 3.0
pointmap_scale: 0.2
