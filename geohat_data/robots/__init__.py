"""Robot facts, one module per robot (as ManiSkill's agents/robots/<robot>/)."""
