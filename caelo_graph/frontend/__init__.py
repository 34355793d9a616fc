"""The front end of Fig. 1: ring projection, interest points, descriptors, matching, keyframes, EIP ICP."""
