"""Converters of recordings into Episodes: ManiSkill / MS-HAB h5 files and ROS bags (sim
rollouts are made in `geohat_data.sim`)."""
