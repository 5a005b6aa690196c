"""The simulated hardware: robot, scene, kinematics, control, observer, contact, follower, env,
teleoperation and the physics checks. It imports nothing above it (tasks, policy, stages, CLI)."""
