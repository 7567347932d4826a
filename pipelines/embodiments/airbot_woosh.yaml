# The paper's real robot: AIRBOT Play 6-DoF arm (joint position control) with a parallel gripper
# (0-60 mm), on a Woosh wheeled base (linear and angular velocity, limited to 0.2 m/s and
# 0.3 rad/s). No torso or head joints: the policy runs at 10 Hz with a 9-dim action.
# Written by `geohat-data convert` from ROS bags (pipelines/real/airbot_woosh.yaml).
name: airbot_woosh
control_hz: 10
state:
  # What the recordings hold: follower joint positions, the gripper opening, joint velocities
  # (recorded, or differentiated where the driver leaves them empty) and the measured base
  # velocity (odometry; zero where a bag has none). No TCP pose: the bags carry no arm model.
  names: [
    qpos_joint1, qpos_joint2, qpos_joint3, qpos_joint4, qpos_joint5, qpos_joint6,
    gripper_opening,
    qvel_joint1, qvel_joint2, qvel_joint3, qvel_joint4, qvel_joint5, qvel_joint6,
    base_linear_velocity, base_angular_velocity]
  units: "rad; gripper 0 (closed) .. 1 (open, 60 mm); rad/s; base m/s and rad/s"
action:
  # Physical units, not normalized: the dataset's min/max statistics normalize them.
  dims:
    - {name: joint1, kind: absolute, scale: "rad (joint position target)"}
    - {name: joint2, kind: absolute, scale: "rad (joint position target)"}
    - {name: joint3, kind: absolute, scale: "rad (joint position target)"}
    - {name: joint4, kind: absolute, scale: "rad (joint position target)"}
    - {name: joint5, kind: absolute, scale: "rad (joint position target)"}
    - {name: joint6, kind: absolute, scale: "rad (joint position target)"}
    - {name: gripper, kind: absolute, scale: "0 closed .. 1 open (60 mm)"}
    - {name: base_linear, kind: velocity, scale: "m/s, |v| <= 0.2"}
    - {name: base_angular, kind: velocity, scale: "rad/s, |w| <= 0.3"}
  # The paper's decomposition for the real robot: arm = 6 joints + gripper (7), base = 2.
  subspaces:
    arm: [0, 1, 2, 3, 4, 5, 6]
    base: [7, 8]
