"""Sources that turn recordings (ManiSkill / MS-HAB h5, sim rollouts, ROS bags) into Episodes."""
