# ROS bag topic map of the paper's real robot (schema: bag_map): AIRBOT Play 6-DoF arm with a
# parallel gripper (teleoperated from an AIRBOT leader arm), a Woosh wheeled base and two RealSense
# D455 cameras (head, wrist) streaming aligned RGB-D at 640x480, 30 FPS.
# Every topic is a list of candidates, the first one present in a bag wins: realsense-ros names
# cameras /<camera>/... in ROS1 and /<namespace>/<name>/... in ROS2 (here namespace = the camera).
# Copy this file and pass it with `geohat-data convert --config my_map.yaml`; `geohat-data
# inspect-bag BAG` lists a bag's topics, types, rates and gaps to write one.
name: airbot_woosh
description: AIRBOT Play + Woosh base + 2x RealSense D455 (head, wrist), teleoperated
embodiment: airbot_woosh

image:
  size: [128, 128]        # [height, width] stored, as in simulation
  crop: center            # largest centred crop with the output's aspect: 640x480 -> 480x480 at x=80
  depth_resize: nearest   # the source pixel under each output pixel centre (never a blend)

cameras:
  head:
    color:
      - /head_camera/color/image_raw
      - /head_camera/camera/color/image_raw
      - /head_camera/color/image_raw/compressed
      - /head_camera/camera/color/image_raw/compressed
    depth:
      - /head_camera/aligned_depth_to_color/image_raw
      - /head_camera/camera/aligned_depth_to_color/image_raw
      - /head_camera/aligned_depth_to_color/image_raw/compressedDepth
      - /head_camera/camera/aligned_depth_to_color/image_raw/compressedDepth
    camera_info:
      - /head_camera/color/camera_info
      - /head_camera/camera/color/camera_info
    depth_encoding: auto  # any lossless encoding; JPEG depth is refused
    depth_scale_m: 0.001  # RealSense 16UC1 is millimetres
    # optical_frame: head_camera_color_optical_frame  # with tf (below): OpenCV axes, z forward
  wrist:
    color:
      - /wrist_camera/color/image_raw
      - /wrist_camera/camera/color/image_raw
      - /wrist_camera/color/image_raw/compressed
      - /wrist_camera/camera/color/image_raw/compressed
    depth:
      - /wrist_camera/aligned_depth_to_color/image_raw
      - /wrist_camera/camera/aligned_depth_to_color/image_raw
      - /wrist_camera/aligned_depth_to_color/image_raw/compressedDepth
      - /wrist_camera/camera/aligned_depth_to_color/image_raw/compressedDepth
    camera_info:
      - /wrist_camera/color/camera_info
      - /wrist_camera/camera/color/camera_info
    depth_encoding: auto
    depth_scale_m: 0.001
    # optical_frame: wrist_camera_color_optical_frame

arm:
  # Follower joint state (sensor_msgs/JointState, mapped by name, any order in the message).
  joint_names: [joint1, joint2, joint3, joint4, joint5, joint6]
  state:
    topic: /airbot_play/joint_states
    max_age_s: 0.05
  # Joint targets the follower was commanded with (the leader arm's positions): JointState (by
  # name) or Float64MultiArray (joint_names order).
  command:
    topic: [/airbot_play/set_target_joint_q, /airbot_replay/joint_states]
    max_age_s: 0.2

gripper:
  # AIRBOT's gripper position, std_msgs/Float64 in 0 (closed) .. 1 (open, 60 mm).
  state:
    topic: /airbot_play/gripper/position
    range: [0.0, 1.0]
    max_age_s: 0.2
  # Unverified name: AIRBOT's gripper target topic as bridged into the bag.
  command:
    topic: [/airbot_play/gripper/set_position, /airbot_replay/gripper/position]
    range: [0.0, 1.0]
    max_age_s: 0.2

base:
  # The Woosh velocity command is a service; bags hold it only as a bridged Twist topic.
  command:
    topic: [/cmd_vel, /woosh/cmd_vel]
    timeout_s: 0.5
    required: false       # no topic: the base stood still (zero base actions, reported)
  state:
    topic: [/odom, /woosh/odom]
    max_age_s: 0.2
    required: false       # no topic: zero base-velocity state (reported)
  # The paper's safety limits during collection and execution.
  max_linear_mps: 0.2
  max_angular_radps: 0.3

actions:
  arm: command            # leader / command; the follower's next state where it is stale
  gripper: command
  base: command

# Camera poses from TF (optional): uncomment this section and each camera's optical_frame to
# store data/<camera>/cam_pose_wrt_base, the optical frame's pose in base_frame at the time of
# the colour frame each step takes. Every bag must then record TF (the chain from base_frame to
# both optical frames: static on /tf_static, the arm's links on /tf); a dataset holds poses for
# every episode or for none, so convert bags without TF with this section commented out.
# tf:
#   topics: [/tf]               # dynamic, stamped transforms (every listed topic is read)
#   static_topics: [/tf_static] # latched transforms, valid at any time
#   base_frame: base_link
#   max_gap_s: 0.1              # interpolate across at most this between two /tf messages

time:
  stamps: header          # header stamps where usable, bag time where a message has none
  image_tolerance: 0.5    # frames: a grid step takes the nearest frame within half a period
  max_clock_offset_s: 0.5 # a header clock further than this from bag time is foreign: re-based
  max_stamp_jump_s: 1.0   # a stamp whose latency deviates more than this is a glitch: bag time
  max_gap_s: 0.5          # kept steps further apart than this split the episode
  gap_policy: split       # split | reject
  min_episode_steps: 10   # pieces shorter than this are dropped
