"""The simulated tracker: physics, hand kinematics, motion, optical ground truth, sessions and their variation."""
