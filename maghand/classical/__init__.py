"""The model-based route: marker inverse, hand IK, the direct fit of the pose, Cramér–Rao bounds."""
